"""Unit tests of the estimator's steps on depth maps built by hand (no simulator, no data files).

The scene: a flat wall at 2 m with two rectangular holes the size of EPAL
fork pockets, seen by a level camera; what lies behind the holes is far away.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from appliance.estimator import Estimator, face, pockets, quality, rectangles, rough_pose, select, slicing, stats, types
from appliance.estimator.level import contact_index, level_frame, sanitize_depth
from appliance.estimator.model import PalletModel
from appliance.estimator.quality import measure_quality
from appliance.estimator.template import build_template
from appliance.geometry import Mount, PalletPose, d415_intrinsics
from appliance.pallet_types import epal, epal_long
from appliance.settings import EstimatorSettings, TargetSettings

INTR = d415_intrinsics(848, 480)
FACE_Z = 2000.0


def wall_with_pockets(z: float = FACE_Z, width_mm: float = 227.5, height_mm: float = 100.0,
                      centre_mm: float = 186.25) -> np.ndarray:
    """Camera depth (mm) of a fronto-parallel wall at z with two pocket-sized holes around the optical axis."""
    depth = np.full((INTR.height, INTR.width), z, dtype=np.float32)
    for cx in (-centre_mm, centre_mm):
        u0 = round(INTR.cx + (cx - width_mm / 2) * INTR.fx / z)
        u1 = round(INTR.cx + (cx + width_mm / 2) * INTR.fx / z)
        v0 = round(INTR.cy + (-height_mm / 2) * INTR.fy / z)
        v1 = round(INTR.cy + (height_mm / 2) * INTR.fy / z)
        depth[v0:v1, u0:u1] = 6000.0
    return depth


def view_of(depth: np.ndarray, mount: Mount | None = None):
    return level_frame(depth, INTR, mount or Mount(600.0, 0.0, 0.0), floor_known=False)


def test_level_frame_of_a_pitched_camera_makes_a_vertical_wall_level():
    """A wall perpendicular to the floor keeps one level distance even when the camera looks down."""
    pitch = -6.0
    mount = Mount(600.0, pitch, 0.0)
    rot = mount.level_from_camera()
    # Build the depth a pitched camera sees of a vertical wall at level z = 2000.
    u, v = np.meshgrid(np.arange(INTR.width), np.arange(INTR.height))
    rays = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones_like(u, dtype=float)], -1)
    depth = (2000.0 / (rays @ rot.T)[..., 2]).astype(np.float32)
    view = level_frame(depth, INTR, mount, floor_known=False)
    assert np.allclose(view.z, 2000.0, atol=0.5)
    assert view.step == 2


def test_sanitize_depth_zeroes_nan_inf_and_negative():
    raw = np.array([[np.nan, np.inf, -5.0, 1.5]], dtype=np.float32)
    out = sanitize_depth(raw, 1.0)
    assert out.tolist() == [[0.0, 0.0, 0.0, 1500.0]]


def test_slices_cover_the_range_and_are_deep_enough_for_the_pallet_type():
    s = EstimatorSettings()
    starts = slicing.slice_starts(s)
    assert starts[0] <= s.min_range_mm and starts[-1] + s.slice_depth_mm >= s.max_range_mm
    assert np.allclose(np.diff(starts), s.slice_step_mm)
    # EPAL's 800 mm face spans 207 mm at 15 deg: Table A.1's 400/100 mm slices hold it; epal-long's 311 mm do not
    thesis = EstimatorSettings(max_yaw_deg=15.0)
    assert slicing.fitted_depth_mm(thesis, epal()) == 400.0
    assert slicing.fitted_depth_mm(thesis, epal_long()) == 420.0
    # at the default search_yaw_deg, 25 deg: 338 mm and 507 mm of depth (faces turned further, up to max_yaw_deg,
    # are found by the front view's turned planes, not by deeper slices)
    assert Estimator(s, epal_long()).settings.slice_depth_mm == 610.0
    assert Estimator(s, epal()).settings.slice_depth_mm == 440.0
    assert s.max_yaw_deg > s.searched_yaw_deg == s.search_yaw_deg == 25.0
    shallow = EstimatorSettings(slice_depth_mm=200.0, slice_step_mm=100.0)
    depth = slicing.fitted_depth_mm(shallow, epal())
    assert depth - shallow.slice_step_mm > epal().face_width_mm * math.sin(math.radians(shallow.searched_yaw_deg))
    # the one statement of the rule, shared with the config check: w·sin(searched yaw) of overlap
    assert slicing.min_overlap_mm(800.0, 15.0) == 800.0 * math.sin(math.radians(15.0))
    assert round(slicing.min_overlap_mm(1200.0, 15.0)) == 311


def test_only_occupied_slices_are_searched():
    view = view_of(wall_with_pockets())
    occ = slicing.occupied_slices(view.z, slicing.slice_starts(EstimatorSettings()), 400.0, 1000.0)
    assert occ and all(z0 <= FACE_Z <= z0 + 400.0 for z0 in occ)


def test_rectangles_finds_the_two_holes_and_not_the_solid_as_hole():
    view = view_of(wall_with_pockets())
    mask = slicing.slice_mask(view.z, 1800.0, 400.0)
    holes = rectangles.find_rectangles(mask, 5, 5, 200, 100, holes_only=True)
    assert len(holes) == 2
    expected_w = 227.5 * INTR.fx / FACE_Z / view.step
    for h in holes:
        assert h.hole
        assert h.width_px == pytest.approx(expected_w, abs=1.5)


def test_a_bitten_pocket_is_found_by_its_core_and_a_blob_is_not():
    """Issue 16: a stereo camera's pocket hole has rounded corners and leaks through the bitten board below into
    the dropouts beside it, so it fills only ~0.5 of its minimum-area rectangle; its core box (the median row
    and column extents) is still the pocket. A blob that no rectangle fits stays rejected."""
    mask = np.full((80, 120), 255, np.uint8)
    mask[20:44, 30:90] = 0                                       # the pocket: 60 × 24 px
    for r, c in ((20, 30), (20, 89), (43, 30), (43, 89)):        # rounded corners, 3 px
        cv2.circle(mask, (c, r), 3, 255, -1)
    mask[20:44, 30:90][:2, :2] = mask[20:44, 30:90][:2, -2:] = 255
    mask[44:70, 40:46] = 0                                       # the leak down into the speckled beam ...
    mask[60:75, 10:50] = 0                                       # ... and the dropouts it joins
    borders = rectangles.contours(mask)
    hole = next(c for c, p in zip(borders.found, borders.parents.tolist(), strict=True) if p != -1)
    (_, _), (rw, rh), _ = cv2.minAreaRect(hole)
    assert cv2.contourArea(hole) < rectangles.MIN_FILL * rw * rh   # one joined hole, no rectangle as a whole
    holes = rectangles.find_rectangles(mask, 20, 10, 100, 40, holes_only=True)
    assert len(holes) == 1 and holes[0].core
    assert holes[0].width_px == pytest.approx(60, abs=2.0) and holes[0].height_px == pytest.approx(24, abs=2.0)
    assert holes[0].centre == pytest.approx([59.5, 31.5], abs=1.5)
    blob = np.full((80, 120), 255, np.uint8)
    blob[20:30, 30:80] = blob[20:60, 30:40] = 0                   # an L of two 10 px bars: no rectangle's core
    assert rectangles.find_rectangles(blob, 20, 10, 100, 60, holes_only=True) == []


def test_order_corners_is_tl_tr_br_bl():
    pts = np.array([[10, 20], [0, 0], [10, 0], [0, 20]])
    assert rectangles.order_corners(pts).tolist() == [[0, 0], [10, 0], [10, 20], [0, 20]]


def test_pockets_are_measured_in_millimetres_and_paired():
    s, pt = EstimatorSettings(), PalletModel.build(epal())
    view = view_of(wall_with_pockets())
    mask = slicing.slice_mask(view.z, 1800.0, s.slice_depth_mm)
    holes = rectangles.find_rectangles(mask, *pockets.pixel_limits(view, pt, s, 1800.0), holes_only=True)
    pairs = pockets.best_pairs(holes, mask, view, pt, s, 1800.0)
    assert len(pairs) == 1
    p = pairs[0]
    for pocket in (p.left, p.right):
        assert pocket.width_mm == pytest.approx(227.5, abs=12.0)
        assert pocket.height_mm == pytest.approx(100.0, abs=12.0)
        assert pocket.centre[2] == pytest.approx(FACE_Z, abs=5.0)
    assert p.left.centre[0] < p.right.centre[0]


def test_holes_of_the_wrong_size_are_not_pockets():
    s, pt = EstimatorSettings(), PalletModel.build(epal())
    view = view_of(wall_with_pockets(width_mm=330.0, centre_mm=250.0))
    mask = slicing.slice_mask(view.z, 1800.0, s.slice_depth_mm)
    holes = rectangles.find_rectangles(mask, 2, 2, 400, 200, holes_only=True)
    assert len(holes) == 2
    assert pockets.best_pairs(holes, mask, view, pt, s, 1800.0) == []


@pytest.mark.parametrize(("distance_mm", "paired"), [(372.5, True), (395.0, True), (420.0, False), (440.0, False)])
def test_two_neighbours_facing_pockets_are_not_a_pair(distance_mm, paired):
    """Two EPALs 0-50 mm apart put the right pocket of one 427.5-477.5 mm from the left pocket of the other: within
    the pair gate's 50 mm of a pair's 372.5 when measured a little short (420 mm here), and the pose between the
    two pallets was accepted. A pair nearer that across distance than its own is none; one 22.5 mm long still is."""
    s, pt = EstimatorSettings(), PalletModel.build(epal())
    view = view_of(wall_with_pockets(centre_mm=distance_mm / 2.0))
    mask = slicing.slice_mask(view.z, 1800.0, s.slice_depth_mm)
    holes = rectangles.find_rectangles(mask, *pockets.pixel_limits(view, pt, s, 1800.0), holes_only=True)
    assert len(holes) == 2
    assert bool(pockets.best_pairs(holes, mask, view, pt, s, 1800.0)) == paired
    assert pockets.straddles(distance_mm, epal()) != paired


def test_rough_pose_of_a_frontal_wall():
    s, pt = EstimatorSettings(), PalletModel.build(epal())
    view = view_of(wall_with_pockets())
    mask = slicing.slice_mask(view.z, 1800.0, s.slice_depth_mm)
    holes = rectangles.find_rectangles(mask, *pockets.pixel_limits(view, pt, s, 1800.0), holes_only=True)
    pose = rough_pose.rough_pose(pockets.best_pairs(holes, mask, view, pt, s, 1800.0)[0])
    assert abs(pose.x_mm) < 10 and abs(pose.y_mm) < 10
    assert pose.z_mm == pytest.approx(FACE_Z, abs=5.0)
    assert abs(pose.yaw_deg) < 1.0


def test_floor_closing_turns_u_shapes_into_holes():
    mask = np.zeros((60, 100), np.uint8)
    mask[10:40, 10:90] = 255
    mask[20:40, 25:45] = 0      # two U-shaped openings reaching the bottom of the solid
    mask[20:40, 55:75] = 0
    contact = np.zeros_like(mask)
    contact[35:40] = 255
    assert rectangles.find_rectangles(mask, 3, 3, 50, 50, holes_only=True) == []
    closed = face.close_floor_contacts(mask, contact, max_gap_px=30, drop_px=0)
    assert len(rectangles.find_rectangles(closed, 3, 3, 50, 50, holes_only=True)) == 2
    # A gap wider than the limit stays open.
    assert rectangles.find_rectangles(face.close_floor_contacts(mask, contact, 5, 0), 3, 3, 50, 50,
                                      holes_only=True) == []


def test_face_bottom_closing_draws_under_the_face():
    mask = np.zeros((60, 100), np.uint8)
    mask[10:40, 10:90] = 255
    mask[20:40, 25:45] = 0
    solids = rectangles.find_rectangles(mask, 10, 10, 100, 60, solid_fill=0.4)
    closed = face.close_face_bottom(mask, solids[0], 3)
    assert len(rectangles.find_rectangles(closed, 3, 3, 50, 50, holes_only=True)) == 1


@pytest.mark.parametrize("ptype", [epal(), epal_long()])
def test_template_is_the_visible_front(ptype):
    t = build_template(ptype)
    assert len(t.points) > 300
    assert t.points[:, 2].max() <= 200.0 + 1e-6
    assert np.abs(t.points[:, 0]).max() <= ptype.face_width_mm / 2 + 1e-6
    # No point on the hidden underside of the deck nor on faces pointing away from the front.
    assert not np.any(t.normals[:, 2] > 0.5)


def test_quality_of_the_true_pose_beats_a_shifted_pose():
    """r and ε from the projective correspondences: the right pose fits, a 40 mm shift does not."""
    wall = np.full((INTR.height, INTR.width), FACE_Z, dtype=np.float32)
    view = view_of(wall)
    pts = np.stack(np.meshgrid(np.linspace(-300, 300, 30), np.linspace(-50, 50, 6)), -1).reshape(-1, 2)
    true = np.column_stack([pts, np.full(len(pts), FACE_Z)])
    good = measure_quality(true, view, 15.0)
    bad = measure_quality(true + np.array([0.0, 0.0, 40.0]), view, 15.0)
    assert good.fitness == pytest.approx(1.0) and good.rmse_mm < 3.0 and good.q > 3.0
    assert bad.fitness == 0.0 and bad.q == 0.0


def test_the_gate_judges_what_a_coarse_sensor_resolves():
    """A 176 x 132 ToF-like camera (16 mm a pixel at 2.6 m) sees a wall; the template holds points on the wall and on
    a surface it sees edge-on (a deck top at grazing incidence). The thesis' r counts the edge-on points as
    misses, and its 15 mm inliers cut into the wall's own sampling distance; the sensor-aware triple judges the
    resolvable points against their footprint: the true pose passes, a 40 mm shift does not."""
    from appliance.geometry import Intrinsics
    tof = Intrinsics(176, 132, 160.0, 160.0, 88.0, 66.0)
    z = 2600.0
    view = level_frame(np.full((tof.height, tof.width), z, np.float32), tof, Mount(600.0, 0.0, 0.0),
                       floor_known=False)
    g = np.stack(np.meshgrid(np.arange(-500.0, 501.0, 20.0), np.arange(-60.0, 61.0, 20.0)), -1).reshape(-1, 2)
    wall = np.column_stack([g, np.full(len(g), z)])
    # a deck three times the wall's size, seen edge-on (normal up, -y): as on the real ToF frames, most points
    top = np.vstack([np.column_stack([g[:, 0], np.full(len(g), -300.0), z + 100.0 + k + g[:, 1]])
                     for k in (0.0, 140.0, 280.0)])
    points = np.vstack([wall, top])
    normals = np.vstack([np.tile([0.0, 0.0, -1.0], (len(wall), 1)), np.tile([0.0, -1.0, 0.0], (len(top), 1))])
    good = measure_quality(points, view, 15.0, normals)
    bad = measure_quality(points + np.array([0.0, 0.0, 40.0]), view, 15.0, normals)
    assert good.fitness < 0.5 and good.q < 0.5                  # the thesis' Q rejects the right pose here
    assert good.sensor_fitness > 0.95 and good.sensor_q > 0.5    # the sensor-aware one accepts it
    assert bad.sensor_fitness == 0.0 and bad.sensor_q == 0.0
    # Without normals (no surface to judge resolvability on) only the thesis' triple is measured.
    assert measure_quality(points, view, 15.0).sensor_q == 0.0


def test_too_little_resolvable_template_is_not_judged_resolvable():
    """When nearly every template point is seen edge-on there is nothing the sensor can confirm: sensor_q 0."""
    wall = np.full((INTR.height, INTR.width), FACE_Z, dtype=np.float32)
    view = view_of(wall)
    g = np.stack(np.meshgrid(np.linspace(-30, 30, 30), np.linspace(-50, 50, 6)), -1).reshape(-1, 2)
    pts = np.column_stack([g, np.full(len(g), FACE_Z)])
    edge_on = np.tile([1.0, 0.0, 0.0], (len(pts), 1))   # normals across the rays (cos < 0.02: footprint > 150 mm)
    assert measure_quality(pts, view, 15.0, edge_on).sensor_q == 0.0
    assert measure_quality(pts, view, 15.0, np.tile([0.0, 0.0, -1.0], (len(pts), 1))).sensor_q > 3.0


def test_select_rules_and_merge():
    poses = [PalletPose(-900, 0, 2000, 0), PalletPose(100, 0, 2500, 0), PalletPose(700, 0, 1500, 0)]
    assert select.choose(poses, TargetSettings(rule="forward")) == 1
    assert select.choose(poses, TargetSettings(rule="nearest")) == 2
    assert select.choose(poses, TargetSettings(rule="leftmost")) == 0
    assert select.choose(poses, TargetSettings(rule="rightmost")) == 2
    assert select.choose(poses, TargetSettings(rule="index", index=1)) == 1
    # lateral is positive to the left (docs/fieldbus.md): the pallet 700 mm right of the camera is at -700
    assert select.choose(poses, TargetSettings(rule="expected", expected_lateral_mm=-650,
                                               expected_distance_mm=1600, tolerance_mm=200)) == 2
    assert select.choose(poses, TargetSettings(rule="expected", expected_lateral_mm=0,
                                               expected_distance_mm=4000, tolerance_mm=200)) is None
    dup = [*poses, PalletPose(110, 0, 2520, 0)]
    merged = select.merge(dup, lambda p: p, lambda p: p.z_mm)
    assert len(merged) == 3 and math.isclose(merged[1].z_mm, 2000)


def test_stack_rule_leaves_only_the_bottom_pallet_a_target():
    """Faces one above the other (a stack: within a face width, one pallet height higher) are two pallets, not
    duplicates, and only the lowest is ever chosen, whatever the rule; a rack level above (1.5 m) or a pallet on a
    loaded one (144 + 600 mm) is not a stack, and a pallet beside the stack nearer the axis still wins."""
    pt = epal()
    bottom, top = PalletPose(40, 0, 2000, 0), PalletPose(10, -144, 2020, 1)      # level frame: y down
    assert not select.same_pallet(bottom, top)
    assert len(select.merge([top, bottom], lambda p: p, lambda p: p.x_mm)) == 2
    assert select.same_pallet(bottom, PalletPose(60, 30, 2050, 0))              # a duplicate stays one
    for rule in ("forward", "nearest", "leftmost", "rightmost", "expected"):
        hint = TargetSettings(rule=rule, expected_lateral_mm=-10, expected_distance_mm=2020, tolerance_mm=500)
        assert select.choose([top, bottom], hint, pt) == 1
    third = PalletPose(30, -290, 1990, 0)
    assert select.stacked([top, bottom, third], pt) == [True, False, True]
    assert select.choose([top, third, bottom], TargetSettings(), pt) == 2
    # the stack's bottom pallet only partly found still holds the top one up
    assert select.choose([top], TargetSettings(), pt, supports=[bottom]) is None
    assert select.stacked([PalletPose(0, -1500, 2000, 0), bottom], pt) == [False, False]
    assert select.stacked([PalletPose(0, -744, 2000, 0), bottom], pt) == [False, False]
    assert select.stacked([PalletPose(40 + 850, -144, 2000, 0), bottom], pt) == [False, False]
    beside = PalletPose(-5, 0, 2000, 0)
    assert select.choose([top, bottom, beside], TargetSettings(), pt) == 2
    assert select.choose([top, bottom], TargetSettings()) == 0                  # without a pallet type: the rule


def _cand(x: float, reason: str | None = None, y: float = 0.0, q: float = 2.0, z: float = 2000.0):
    from appliance.estimator.measurement import Candidate
    p = PalletPose(x, y, z, 0.0)
    return Candidate(None, p, p, quality.Quality(0.8, 4.0, q), reason, (0, 0, 1, 1), judged=True)


def _conclude(cands, focus=None, tracking=False):
    """The estimator's choice code on a synthetic candidate list (finishing steps, gate and face probe left out:
    no depth image)."""
    from collections import defaultdict

    from appliance.estimator.context import FrameContext
    est = Estimator()
    est._finish = lambda ctx, c: c
    est._gated = lambda ctx, c: c
    probe, select.face_beside = select.face_beside, lambda *a, **k: None
    under, select.pallet_under = select.pallet_under, lambda *a, **k: False
    try:
        return est._conclude(FrameContext(None, defaultdict(float), None), list(cands), focus, tracking)
    finally:
        select.face_beside, select.pallet_under = probe, under


def test_target_unclear_when_the_pallet_the_rule_prefers_is_only_partly_found():
    """A neighbour is not reported as the target while the pallet nearer the forward axis was found but rejected
    for its evidence (low Q, pockets unseen): found, not accepted, ``target_unclear``, the neighbour still a
    candidate. A rejection for a pose no pallet has (yaw beyond the limit: a wall), a partly found one not
    preferred by more than MERGE_MM (the switch margin for the tracker's target, the focus) leaves the choice alone;
    the top of a stack whose bottom is partly found is never the target either."""
    neighbour = _cand(-900.0)
    for reason in sorted(select.PARTLY_FOUND):
        m = _conclude([neighbour, _cand(60.0, reason, q=0.5)])
        assert (m.found, m.accepted, m.reason) == (True, False, "target_unclear")
        assert neighbour in m.candidates and m.pallets_seen == 1
    for junk in ("yaw_limit", "out_of_range", "below_floor", "sparse_cloud", "refine_diverged"):
        m = _conclude([neighbour, _cand(60.0, junk, q=0.5)])
        assert m.accepted and m.target is neighbour
    # preferred by less than MERGE_MM: the accepted one stays the target
    m = _conclude([_cand(-200.0), _cand(-100.0, "low_quality", q=0.5)])
    assert m.accepted and m.target.pose.x_mm == -200.0
    # the rule's own choice accepted: a partly found pallet farther off the axis changes nothing
    m = _conclude([_cand(50.0), neighbour, _cand(800.0, "low_quality", q=0.5)])
    assert m.accepted and m.target.pose.x_mm == 50.0
    # the tracker's target (focus) is the neighbour: it stays the target while the partly found pallet is
    # preferred by less than the tracker's switch margin, and is let go beyond it (issue 16)
    near = _cand(-150.0)                                           # preferred by 90 mm < 200 mm
    m = _conclude([near, _cand(60.0, "low_quality", q=0.5)], focus=near.pose)
    assert m.accepted and m.target is near
    m = _conclude([neighbour, _cand(60.0, "low_quality", q=0.5)], focus=neighbour.pose)
    assert (m.found, m.accepted, m.reason) == (True, False, "target_unclear")
    # a stack: top accepted, bottom partly found
    m = _conclude([_cand(10.0, y=-144.0), _cand(40.0, "pockets_missing", q=0.5)])
    assert (m.found, m.accepted, m.reason) == (True, False, "target_unclear") and m.pallets_seen == 1
    # nothing partly found: the neighbour is all there is, and is the target
    m = _conclude([neighbour])
    assert m.accepted and m.target is neighbour


def test_a_pallet_the_budget_left_unregistered_holds_up_a_neighbour_the_rule_prefers_less():
    """A candidate the frame budget left unregistered (``not_registered``, at its rough pose) is not known to be
    no pallet: where the rule prefers it to the accepted one by more than MERGE_MM the target is unclear, as for
    a partly found one (mixed 501 frame 39: the CP1 ahead left so, the EPAL 1.1 m beside it reported); farther
    off the axis it changes nothing."""
    from appliance.estimator.estimator import NOT_REGISTERED
    neighbour = _cand(700.0)
    m = _conclude([neighbour, _cand(-400.0, NOT_REGISTERED, q=0.0)])
    assert (m.found, m.accepted, m.reason) == (True, False, "target_unclear") and neighbour in m.candidates
    m = _conclude([neighbour, _cand(900.0, NOT_REGISTERED, q=0.0)])
    assert m.accepted and m.target is neighbour


def test_a_target_standing_in_another_accepted_pallet_is_unclear_unless_it_fits_clearly_better():
    """Two accepted EPAL faces (800 mm) 700 mm apart overlap by 100 mm: one of them is not where it was found, so
    the target is unclear, both still candidates; where the target's sensor Q is more than 1.5 times the other's
    the other is the ghost and the target stands; 760 mm apart (40 mm, within two poses' errors), at another
    height (a stack) or 200 mm deeper they do not collide."""
    def cand(x: float, q: float, y: float = 0.0, z: float = 2000.0):
        c = _cand(x, y=y, z=z)
        return replace(c, quality=quality.Quality(0.8, 4.0, q, 0.8, 4.0, q))
    m = _conclude([cand(0.0, 2.0), cand(700.0, 2.0)])
    assert (m.found, m.accepted, m.reason, m.pallets_seen) == (True, False, "target_unclear", 2)
    m = _conclude([cand(0.0, 1.2), cand(700.0, 2.0)])
    assert (m.accepted, m.reason) == (False, "target_unclear")
    m = _conclude([cand(0.0, 3.1), cand(700.0, 2.0)])
    assert m.accepted and m.target.pose.x_mm == 0.0
    for other in (cand(760.0, 2.0), cand(700.0, 2.0, y=-144.0), cand(700.0, 2.0, z=2200.0)):
        m = _conclude([cand(0.0, 2.0), other])
        assert m.accepted and m.target.pose.x_mm == 0.0
    assert types.faces_collide(PalletPose(0, 0, 2000, 0), 800, PalletPose(700, 0, 2000, 0), 800)
    assert not types.faces_collide(PalletPose(0, 0, 2000, 0), 800, PalletPose(760, 0, 2000, 0), 800)
    assert types.faces_collide(PalletPose(0, 0, 2000, 0), 1200, PalletPose(900, 0, 2000, 0), 800)   # 100 mm


def test_a_rule_tie_is_no_target():
    """Two accepted pallets the rule prefers within [estimator] tie_mm (25) of each other: a vehicle between them has
    neither straight ahead, so the frame says target_unclear with both still candidates; 40 mm apart the rule
    picks; the tracker's target (the focus) keeps its place; tie_mm = 0 lets the rule pick; a pallet of the
    target's own column (another height) or standing on it is no rival."""
    pt, rule = epal(), TargetSettings()
    m = _conclude([_cand(420.0), _cand(-430.0)])
    assert (m.found, m.accepted, m.reason, m.pallets_seen) == (True, False, "target_unclear", 2)
    m = _conclude([_cand(420.0), _cand(-460.0)])
    assert m.accepted and m.target.pose.x_mm == 420.0
    tied = _cand(420.0)
    m = _conclude([tied, _cand(-430.0)], focus=tied.pose)
    assert m.accepted and m.target is tied
    a, b = PalletPose(420, 0, 2000, 0), PalletPose(-430, 0, 2000, 0)
    tie = EstimatorSettings().tie_mm
    assert tie == 25.0
    assert select.tied(a, [b], rule, pt, tie) and not select.tied(a, [b], rule, pt, 0.0)
    assert not select.tied(a, [PalletPose(-460, 0, 2000, 0)], rule, pt, tie)
    assert not select.tied(a, [PalletPose(440, -144, 2000, 0)], rule, pt, tie)     # on it: a stack's top
    assert not select.tied(a, [PalletPose(430, -400, 2010, 0)], rule, pt, tie)     # its column, higher
    assert not select.tied(a, [b], TargetSettings(rule="index"), pt, tie)          # counts, no distances
    assert select.tied(a, [PalletPose(-400, 0, 2000, 0)], rule, pt, tie)           # preferred, within the tie


def test_face_plane_fit_recovers_yaw_and_distance_from_face_points():
    """Noisy points on the face rectangles of a pallet at 2 m and 7° yaw; the fit starts 3° and 30 mm off."""
    from appliance.estimator import face_plane
    pt = PalletModel.build(epal())
    truth = PalletPose(150.0, 300.0, 2000.0, 7.0)
    rng = np.random.default_rng(5)
    grid = np.stack(np.meshgrid(np.arange(-400, 400, 4.0), np.arange(-94, 50, 4.0)), -1).reshape(-1, 2)
    dist, gx0, gy0 = pt.face_grid
    on = dist[((grid[:, 1] - gy0) // face_plane.GRID_MM).astype(int), ((grid[:, 0] - gx0) // face_plane.GRID_MM)
              .astype(int)] > 0
    local = np.column_stack([grid[on], rng.normal(0.0, 8.0, on.sum())])
    behind = np.column_stack([rng.uniform(-300, 300, 400), rng.uniform(-50, 50, 400), rng.uniform(80, 600, 400)])
    cloud = np.vstack([local, behind]) @ truth.rotation().T + truth.translation()
    start = PalletPose(truth.x_mm, truth.y_mm, truth.z_mm - 30.0, truth.yaw_deg + 3.0)
    fitted, n, sigma = face_plane.fit_face_plane(pt, start, cloud, pixel_mm=3.0)
    assert n > 1000 and sigma == pytest.approx(8.0, rel=0.3)
    assert fitted.yaw_deg == pytest.approx(truth.yaw_deg, abs=0.3)
    assert fitted.z_mm == pytest.approx(truth.z_mm, abs=3.0)
    # The fit moves the reference point along the face normal only: the truth lies on the fitted plane.
    normal = fitted.rotation() @ np.array([0.0, 0.0, 1.0])
    assert abs((truth.translation() - fitted.translation()) @ normal) < 3.0 and fitted.y_mm == truth.y_mm


def _face_cloud(truth: PalletPose, sigma_mm: float, seed: int, pushed: tuple[float, float, float] | None = None):
    """Level-frame points on EPAL's face rectangles (4 mm grid, Gaussian depth noise) at ``truth``; ``pushed``
    (x0, x1, mm): the block front between x0 and x1 lies that far behind the face."""
    from appliance.estimator import face_plane
    pt = PalletModel.build(epal())
    rng = np.random.default_rng(seed)
    grid = np.stack(np.meshgrid(np.arange(-400, 400, 4.0), np.arange(-94, 50, 4.0)), -1).reshape(-1, 2)
    dist, gx0, gy0 = pt.face_grid
    on = dist[((grid[:, 1] - gy0) // face_plane.GRID_MM).astype(int), ((grid[:, 0] - gx0) // face_plane.GRID_MM)
              .astype(int)] > 0
    local = np.column_stack([grid[on], rng.normal(0.0, sigma_mm, on.sum())])
    if pushed is not None:
        x0, x1, depth = pushed
        block = (local[:, 0] >= x0) & (local[:, 0] < x1) & (local[:, 1] >= -50.0) & (local[:, 1] < 28.0)
        local[block, 2] += depth
    return pt, local @ truth.rotation().T + truth.translation()


def test_face_plane_fit_leaves_a_pushed_in_block_out():
    """A side block pushed 40 mm in, at a D415's 14 mm per-pixel noise (2.3 m): within three σ of the plane, so
    the bands kept it and the least-squares face lay 5.4 mm too far, turned by 1.6°; the block’s median is off by
    40 mm, and the fit leaves that part out."""
    from appliance.estimator import face_plane
    truth = PalletPose(150.0, 300.0, 2300.0, 5.0)
    pt, cloud = _face_cloud(truth, 14.0, 3, pushed=(-400.0, -300.0, 40.0))
    fitted, _, _ = face_plane.fit_face_plane(pt, PalletPose(truth.x_mm, truth.y_mm, truth.z_mm + 5.0,
                                                            truth.yaw_deg), cloud, pixel_mm=3.0)
    assert fitted.z_mm == pytest.approx(truth.z_mm, abs=1.5) and fitted.yaw_deg == pytest.approx(5.0, abs=0.25)
    rects = face_plane.face_rects(epal())
    local = (cloud - truth.translation()) @ truth.rotation()
    dropped = face_plane.off_parts(rects, local[:, 0], local[:, 1], local[:, 2])
    assert [tuple(rects[k]) for k in dropped] == [(-400.0, -300.0, -50.0, 28.0)]
    _, clean = _face_cloud(truth, 14.0, 3)
    local = (clean - truth.translation()) @ truth.rotation()
    assert face_plane.off_parts(rects, local[:, 0], local[:, 1], local[:, 2]).size == 0


def test_a_face_plane_on_one_side_of_the_face_is_one_sided():
    """A face plane whose points all lie on the right-hand block (the rest of the face in view, but not on the
    plane) is one-sided; the whole face, or the right-hand part of a face cut by the image's border, is not."""
    from appliance.estimator import face_plane
    mount = Mount(600.0, 0.0, 0.0)
    view = level_frame(np.zeros((480, 848), np.float32), INTR, mount, floor_known=False)
    truth = PalletPose(0.0, 300.0, 2000.0, 3.0)
    pt, cloud = _face_cloud(truth, 3.0, 4)
    assert not face_plane.one_sided(view, pt, truth, cloud, 3.0, 3.0)
    local = (cloud - truth.translation()) @ truth.rotation()
    right = cloud[local[:, 0] > 250.0]
    assert face_plane.one_sided(view, pt, truth, right, 3.0, 3.0)
    cut = PalletPose(-1650.0, 300.0, 2000.0, 3.0)                # the left part outside the image
    _, cloud = _face_cloud(cut, 3.0, 4)
    local = (cloud - cut.translation()) @ cut.rotation()
    assert not face_plane.one_sided(view, pt, cut, cloud[local[:, 0] > 250.0], 3.0, 3.0)


def test_face_plane_fit_without_enough_face_points_keeps_the_pose():
    from appliance.estimator import face_plane
    pose = PalletPose(0.0, 0.0, 2000.0, 4.0)
    fitted, n, sigma = face_plane.fit_face_plane(PalletModel.build(epal()), pose, np.tile([0.0, 0.0, 2000.0], (10, 1)))
    assert fitted == pose and n < face_plane.MIN_POINTS and sigma == math.inf


def test_face_grid_joins_boards_and_blocks_and_leaves_the_pockets_out():
    from appliance.estimator import face_plane
    dist, gx0, gy0 = face_plane.face_grid(epal())

    def inside(x, y, margin=5.0):
        return dist[int((y - gy0) // face_plane.GRID_MM), int((x - gx0) // face_plane.GRID_MM)] > margin
    assert inside(0.0, -80.0, 10.0)           # deck + cross board strip, 44 mm high across the face
    assert inside(-350.0, 0.0, 10.0)          # a leg (block above its bottom board)
    assert not inside(186.25, 0.0, 0.0)       # the right pocket
    assert not inside(0.0, -95.0, 0.0)        # above the deck


@pytest.mark.parametrize("yaw", [-15.0, 15.0])
def test_pockets_at_15_degrees_yaw_are_expected_narrower_and_pass(yaw):
    """Seen at yaw the nearer block's side wall hides L·tan|yaw| of the opening: the gate allows for it."""
    s, pt = EstimatorSettings(), PalletModel.build(epal())
    hidden = 145.0 * math.tan(math.radians(abs(yaw)))
    seen = 227.5 - hidden - 6.0 - 20.0          # what the pixels gave, ~20 mm short of the expectation
    p = pockets.Pocket(rect=None, corners=np.zeros((4, 3)), width_mm=seen, height_mm=95.0, bottom_y_mm=50.0,
                       top_y_mm=-50.0, centre=np.array([0.0, 0.0, 2000.0]), yaw_deg=yaw)
    expected = pockets.expected_width_mm(p, pt, s.slice_depth_mm, 2000.0 / INTR.fx)
    assert expected == pytest.approx(227.5 - hidden - 2 * 2000.0 / INTR.fx, abs=0.01)
    assert pockets.fits(p, pt, s.pocket_tolerance_mm, expected)
    assert not pockets.fits(p, pt, s.pocket_tolerance_mm)   # the yaw-blind gate of the first cut missed it
    assert pt.wall_depth_mm == pockets.wall_depth_mm(epal()) == pytest.approx(145.0)


def test_measure_reports_the_face_yaw_of_a_slanted_wall():
    """A wall at 10° yaw with two pocket holes: the side points give the face's yaw."""
    yaw = math.radians(10.0)
    u = np.arange(INTR.width)
    rx = (u - INTR.cx) / INTR.fx
    # Plane through (0, 0, 2000) with normal (sin, 0, cos): z = 2000 / (cos + sin·rx)
    z = 2000.0 / (math.cos(yaw) + math.sin(yaw) * rx)
    depth = np.tile(z.astype(np.float32), (INTR.height, 1))
    for cx in (-186.25, 186.25):
        x0, x1 = cx - 113.75, cx + 113.75
        for v in range(round(INTR.cy - 50 * INTR.fy / 2000), round(INTR.cy + 50 * INTR.fy / 2000)):
            xs = rx * depth[v]
            along = xs * math.cos(yaw) - (depth[v] - 2000.0) * math.sin(yaw)
            depth[v, (along > x0) & (along < x1)] = 6000.0
    view = view_of(depth)
    mask = slicing.slice_mask(view.z, 1750.0, 500.0)
    holes = rectangles.find_rectangles(mask, 5, 5, 200, 100, holes_only=True)
    ms = [pockets.measure(h, mask, view) for h in holes]
    assert len(ms) == 2 and all(m is not None for m in ms)
    for m in ms:
        assert m.yaw_deg == pytest.approx(10.0, abs=1.5)


def yawed_face(pose: PalletPose, pt=None, solid: bool = False) -> np.ndarray:
    """Camera depth (mm) of a level camera seeing only a pallet type's front face at a level-frame pose (face
    rectangles of :mod:`appliance.estimator.face_plane`; ``solid`` fills the pockets), far wall behind."""
    from appliance.estimator import face_plane
    pt = pt or epal()
    u, v = np.meshgrid(np.arange(INTR.width, dtype=np.float64), np.arange(INTR.height, dtype=np.float64))
    ray = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones_like(u)], -1)
    normal = pose.rotation() @ np.array([0.0, 0.0, 1.0])
    t = (pose.translation() @ normal) / (ray @ normal)
    q = (ray * t[..., None] - pose.translation()) @ pose.rotation()        # pallet-frame points on the face plane
    rects = face_plane.face_rects(pt)
    if solid:
        rects = np.array([[rects[:, 0].min(), rects[:, 1].max(), rects[:, 2].min(), rects[:, 3].max()]])
    on = np.zeros(u.shape, bool)
    for a, b, c, d in rects:
        on |= (q[..., 0] >= a) & (q[..., 0] < b) & (q[..., 1] >= c) & (q[..., 1] < d)
    return np.where(on, t, 6000.0).astype(np.float32)


def front_view_search(view, pt: PalletModel, s: EstimatorSettings, z0s: tuple[float, ...], planes: str = "own",
                      views=None, turned: list | None = None) -> list:
    """Pocket pairs of :func:`front_view.find_pallets` over the slices at ``z0s``, one ``seen`` list for all of
    them (as a pass of the estimator searches its slices); ``turned``: its ``turned_seen``."""
    from appliance.estimator import front_view
    found: list = []
    seen: list = []
    for z0 in z0s:
        mask = slicing.slice_mask(view.z, z0, s.slice_depth_mm)
        boxes = front_view.face_boxes(rectangles.contours(mask), view, z0, pt, s)
        found += front_view.find_pallets(view, mask, z0, pt, s, boxes, seen, views=views, planes=planes,
                                         turned_seen=turned)
    return found


@pytest.mark.parametrize("yaw", [-14.0, 3.0, 14.0])
def test_front_view_finds_a_yawed_face_and_measures_its_pockets(yaw):
    s, pt = EstimatorSettings(), PalletModel.build(epal())
    truth = PalletPose(120.0, 250.0, 2300.0, yaw)
    found = front_view_search(view_of(yawed_face(truth)), pt, s, (2000.0, 2100.0, 2200.0))
    assert found
    pose = rough_pose.rough_pose(min(found, key=lambda p: p.score))
    assert math.dist((pose.x_mm, pose.y_mm, pose.z_mm), (truth.x_mm, truth.y_mm, truth.z_mm)) < 20.0
    assert pose.yaw_deg == pytest.approx(yaw, abs=1.5)
    for p in (found[0].left, found[0].right):
        assert (abs(p.width_mm - pt.pallet.pocket_width_mm) <= 40.0
                and abs(p.height_mm - pt.pallet.pocket_height_mm) <= 40.0)


def test_turned_beyond_is_a_plane_refined_past_the_searched_fan() -> None:
    from appliance.estimator import front_view
    s = EstimatorSettings()
    planes = [(36.0, 2300.0, 0.0, 0.0, 0.0, 0.0)]
    assert front_view.turned_beyond(planes, s)
    assert not front_view.turned_beyond([(27.5, 2300.0, 0.0, 0.0, 0.0, 0.0)], s)
    assert not front_view.turned_beyond(planes, EstimatorSettings(max_yaw_deg=25.0))


def test_front_view_scores_a_face_cut_by_the_image_edge_over_its_part_in_view():
    """A face whose right end lies 120 mm beyond the image's edge, a tenth of its pixels without depth (a real
    sensor's zeros): scored as a whole (the cells beyond the edge counted as cells that saw no face) it matches
    under MIN_MATCH, as the real ToF recording's frames 44 and 55 did; the last-resort pass of a frame that found
    nothing else (``planes="cut"``: its own planes again, scored over the template's part in view) finds it where
    it is."""
    from appliance.estimator import front_view
    s, pt = EstimatorSettings(), PalletModel.build(epal())
    z = 2300.0
    edge_x = (INTR.width - 1 - INTR.cx) / INTR.fx * z
    truth = PalletPose(edge_x - pt.pallet.face_width_mm / 2.0 + 120.0, 250.0, z, 10.0)
    depth = yawed_face(truth)
    depth[np.random.default_rng(5).random(depth.shape) < 0.1] = 0.0
    view = view_of(depth)

    def search(planes: str) -> list:
        return front_view_search(view, pt, s, (2000.0, 2100.0, 2200.0), planes, front_view.FaceViews((pt,)))

    assert not search("own")
    found = search("cut")
    assert found
    pose = rough_pose.rough_pose(min(found, key=lambda p: p.score))
    assert math.dist((pose.x_mm, pose.y_mm, pose.z_mm), (truth.x_mm, truth.y_mm, truth.z_mm)) < 20.0
    assert pose.yaw_deg == pytest.approx(10.0, abs=1.5)


def test_in_view_scores_discount_only_the_template_beyond_the_edge():
    """A perfect face whose last columns lie beyond the image's edge scores its in-view share; rescored, 1 where at
    least MIN_IN_VIEW of the template and MIN_POCKETS_IN_VIEW of its pockets are in view, unchanged otherwise, and
    nothing is rescored where a placement wholly in view reaches MIN_MATCH."""
    import cv2

    from appliance.estimator import front_view
    tmpl = PalletModel.build(epal()).front_template[0]
    img = np.sign(tmpl).astype(np.float32)
    weight = np.abs(tmpl)
    branches = set()
    for cut in (3, 12, 40):                          # columns beyond the edge: part of a block, a block, a pocket too
        outside = np.zeros(img.shape, bool)
        outside[:, img.shape[1] - cut:] = True
        shown = np.where(outside, np.float32(0.0), img)
        raw = cv2.matchTemplate(shown, tmpl, cv2.TM_CCORR)
        in_view = float(weight[~outside].sum())
        pockets_in_view = float(weight[~outside & (tmpl < 0)].sum() / weight[tmpl < 0].sum())
        assert float(raw[0, 0]) == pytest.approx(in_view, abs=1e-4)
        rescored = float(front_view.in_view_scores(raw, outside, tmpl)[0, 0])
        rescore = in_view >= front_view.MIN_IN_VIEW and pockets_in_view >= front_view.MIN_POCKETS_IN_VIEW
        branches.add(rescore)
        assert rescored == (pytest.approx(1.0, abs=1e-4) if rescore else float(raw[0, 0]))
    assert branches == {True, False}
    assert front_view.in_view_scores(raw, np.zeros(img.shape, bool), tmpl) is raw        # nothing cut: as it was
    # a face wholly in view that reaches MIN_MATCH: no placement is rescored (none may outrank it)
    wide = np.zeros((img.shape[0], img.shape[1] + 30), np.float32)
    wide[:, :img.shape[1]] = img
    beyond = np.zeros(wide.shape, bool)
    beyond[:, -10:] = True
    raw = cv2.matchTemplate(wide, tmpl, cv2.TM_CCORR)
    assert front_view.in_view_scores(raw, beyond, tmpl) is raw


def test_front_view_does_not_take_a_solid_face_for_a_pallet():
    from appliance.estimator import front_view
    s, pt = EstimatorSettings(), PalletModel.build(epal())
    view = view_of(yawed_face(PalletPose(0.0, 250.0, 2300.0, 8.0), solid=True))
    for z0 in (2000.0, 2100.0, 2200.0):
        mask = slicing.slice_mask(view.z, z0, s.slice_depth_mm)
        boxes = front_view.face_boxes(rectangles.contours(mask), view, z0, pt, s)
        assert boxes and not front_view.find_pallets(view, mask, z0, pt, s, boxes)


def test_front_view_finds_the_face_under_a_load_that_holds_most_of_its_solid():
    """A load wider and four times as tall as the pallet, square to the camera on a pallet turned 12° (the real
    ToF recording's tub): the solid's planes are the load's and match no face; its foot's plane does."""
    s, pt = EstimatorSettings(), PalletModel.build(epal())
    truth = PalletPose(0.0, 250.0, 2300.0, 12.0)
    depth = yawed_face(truth)
    on_face = depth < 6000.0
    rows = np.flatnonzero(on_face.any(axis=1))
    cols = np.flatnonzero(on_face.any(axis=0))
    load_px = round(600.0 * INTR.fy / 2300.0)
    # the load's front: a plane 2250 mm ahead, from the face's top row up 600 mm, 100 mm wider than the face
    depth[rows[0] - load_px:rows[0], cols[0] - 20:cols[-1] + 20] = 2250.0
    view = view_of(depth)
    found = {feet: front_view_search(view, pt, s, (1900.0, 2000.0, 2100.0), "foot" if feet else "own")
             for feet in (False, True)}
    assert not found[False]
    pose = rough_pose.rough_pose(min(found[True], key=lambda p: p.score))
    assert math.dist((pose.x_mm, pose.y_mm, pose.z_mm), (truth.x_mm, truth.y_mm, truth.z_mm)) < 20.0
    assert pose.yaw_deg == pytest.approx(12.0, abs=1.5)


def test_wide_planes_are_the_faces_turned_past_the_yaw_range_that_were_not_searched():
    """A solid's planes turned beyond ``search_yaw_deg`` + ``YAW_EXTRA_DEG`` up to ``max_yaw_deg`` (the wide pass
    of a frame that found nothing): a face at 36° is one, at its yaw and offset, unless a plane already searched is
    it; none where ``max_yaw_deg`` is no more than the searched yaw; a face within the range gives none its own
    search did not have."""
    from appliance.estimator import front_view
    s, pt = EstimatorSettings(), PalletModel.build(epal())

    def points(yaw: float):
        truth = PalletPose(100.0, 250.0, 2300.0, yaw)
        view = view_of(yawed_face(truth))
        mask = slicing.slice_mask(view.z, 2000.0, s.slice_depth_mm)
        box = front_view.face_boxes(rectangles.contours(mask), view, 2000.0, pt, s)[0]
        return front_view.solid_points(view, mask, box), truth

    pts, truth = points(36.0)
    offset = truth.x_mm * math.sin(math.radians(36.0)) + truth.z_mm * math.cos(math.radians(36.0))
    # the plane the search within the range found there (ToF frame 45: refined to 31.5° on a face at ~35°, its
    # match 0.77, under MIN_MATCH): another plane
    short = [(31.0, offset, 0.0, 0.0, 0.0, 0.0)]
    wide = front_view.wide_planes(pts, s, pt.pallet.height_mm, short)
    assert wide and wide[0][0] == pytest.approx(36.0, abs=1.0) and wide[0][1] == pytest.approx(offset, abs=20.0)
    assert front_view.wide_planes(pts, s, pt.pallet.height_mm, wide) == []
    assert front_view.wide_planes(pts, replace(s, max_yaw_deg=25.0), pt.pallet.height_mm, []) == []
    assert front_view.wide_planes(pts, replace(s, max_yaw_deg=30.0, search_yaw_deg=35.0), pt.pallet.height_mm, []) == []
    # a face within the range: its planes turned beyond it refine back onto the face, which was searched
    near = points(10.0)[0]
    assert front_view.wide_planes(near, s, pt.pallet.height_mm, front_view.box_planes(near, s)) == []


def test_floor_estimate_recovers_the_mount_of_a_camera_looking_at_a_floor():
    from appliance.estimator.level import estimate_floor
    truth = Mount(650.0, -4.0, 0.8)
    u, v = np.meshgrid(np.arange(INTR.width, dtype=np.float64), np.arange(INTR.height, dtype=np.float64))
    ray = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones_like(u)], -1)
    down = ray @ truth.level_from_camera().T
    with np.errstate(divide="ignore"):
        depth = np.where(down[..., 1] > 0.05, truth.height_mm / down[..., 1], 0.0)
    depth[depth > 8000.0] = 0.0
    depth += np.random.default_rng(2).normal(0.0, 3.0, depth.shape) * (depth > 0)
    m = estimate_floor(depth.astype(np.float32), INTR)
    assert m is not None
    assert m.height_mm == pytest.approx(truth.height_mm, abs=10.0)
    assert m.pitch_deg == pytest.approx(truth.pitch_deg, abs=0.3)
    assert m.roll_deg == pytest.approx(truth.roll_deg, abs=0.3)
    assert estimate_floor(np.zeros_like(depth, dtype=np.float32), INTR) is None


def _reference_floor_closing(mask: np.ndarray, contact: np.ndarray, max_gap_px: int, drop_px: int) -> np.ndarray:
    """The floor closing written plainly (full-image AND, component statistics, a loop over neighbours)."""
    legs = cv2.bitwise_and(mask, contact)
    _, r0, _, rh = cv2.boundingRect(legs)
    if rh == 0:
        return mask
    band = legs[r0:r0 + rh]
    below = np.zeros_like(band)
    below[:-1] = band[1:]
    edge = cv2.bitwise_and(band, cv2.bitwise_not(below))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(edge, connectivity=8)
    if n <= 2:
        return mask
    order = [k for k in 1 + np.argsort(stats[1:, cv2.CC_STAT_LEFT])
             if stats[k, cv2.CC_STAT_WIDTH] >= face.MIN_LEG_PX]
    out = mask.copy()
    for a, b in itertools.pairwise(order):
        ax = int(stats[a, cv2.CC_STAT_LEFT] + stats[a, cv2.CC_STAT_WIDTH] - 1)
        bx = int(stats[b, cv2.CC_STAT_LEFT])
        if not 1 < bx - ax <= max_gap_px:
            continue
        # anchored where each leg's bottom edge is within the tolerance of its lowest row
        rows_a, cols_a = np.nonzero(labels == a)
        rows_b, cols_b = np.nonzero(labels == b)
        ax = int(cols_a[rows_a >= rows_a.max() - face.FACE_BOTTOM_TOL_PX].max())
        bx = int(cols_b[rows_b >= rows_b.max() - face.FACE_BOTTOM_TOL_PX].min())
        ya = r0 + int(rows_a[(cols_a == ax) & (rows_a >= rows_a.max() - face.FACE_BOTTOM_TOL_PX)].max())
        yb = r0 + int(rows_b[(cols_b == bx) & (rows_b >= rows_b.max() - face.FACE_BOTTOM_TOL_PX)].max())
        quad = np.array([[ax, ya], [bx, yb], [bx, yb + drop_px + 1], [ax, ya + drop_px + 1]], dtype=np.int32)
        cv2.fillConvexPoly(out, quad, 255)
    return out


def test_floor_closing_from_contact_pixels_matches_the_contact_image():
    """The fast paths (contact pixel list, labels without statistics) join the same legs as the first version."""
    rng = np.random.default_rng(7)
    for _ in range(40):
        mask = np.zeros((60, 120), np.uint8)
        mask[10:40, 5:115] = 255
        for x0 in rng.integers(10, 100, size=3):
            mask[rng.integers(18, 25):40, x0:x0 + rng.integers(4, 15)] = 0
        mask[rng.integers(30, 40, size=30), rng.integers(0, 120, size=30)] = 0
        contact = np.zeros_like(mask)
        contact[rng.integers(33, 37):42] = 255
        gap = int(rng.integers(5, 30))
        expected = _reference_floor_closing(mask, contact, gap, 2)
        assert np.array_equal(face.close_floor_contacts(mask, contact, gap, 2), expected)
        assert np.array_equal(face.close_floor_contacts(mask, contact, gap, 2, contact_index(contact)), expected)


def test_floor_closing_of_stacked_slices_matches_each_slice_closed_alone():
    """All of a frame's slices closed at once (one labelling of their stacked edge bands, the order of equal left
    columns as np.argsort gives it per slice) join the same legs as the first version, slice by slice."""
    rng = np.random.default_rng(11)
    ties = 0
    for _ in range(60):
        h, w = int(rng.integers(20, 60)), int(rng.integers(20, 120))
        contact = np.zeros((h, w), np.uint8)
        contact[int(rng.integers(0, h - 5)):] = 255
        contact[rng.integers(0, h, size=20), rng.integers(0, w, size=20)] = 0
        masks = []
        for _ in range(int(rng.integers(1, 7))):
            mask = np.zeros((h, w), np.uint8)
            for _ in range(int(rng.integers(1, 15))):
                y, x = int(rng.integers(0, h)), int(rng.integers(0, w))
                mask[y:y + int(rng.integers(1, 8)), x:x + int(rng.integers(1, 20))] = 255
            masks.append(mask)
        gaps = [int(rng.integers(2, 40)) for _ in masks]
        closed = face.close_floor_contacts_slices(np.stack(masks), contact_index(contact), gaps, [2] * len(masks))
        for mask, gap, out in zip(masks, gaps, closed, strict=True):
            assert np.array_equal(out, _reference_floor_closing(mask, contact, gap, 2))
            _, _, stats, _ = cv2.connectedComponentsWithStats(mask & contact, connectivity=8)
            ties += len(set(stats[1:, 0].tolist())) < len(stats) - 1
    assert ties > 10                                   # legs with equal left columns were among the cases


def test_floor_closing_keeps_the_pocket_height_beside_specks_and_side_walls():
    """The strip joins the legs' bottoms on the face: not a speck a few rows above the floor line at a block's
    edge, nor the end of a block side wall's bottom rising into the pocket (yaw) — either cut the pocket short
    (tuning frames: 46-66 mm instead of ~80 mm measured, and the frame fell back to the front view)."""
    mask = np.zeros((60, 120), np.uint8)
    mask[10:41, 5:115] = 255
    mask[20:41, 30:60] = 0                        # pocket 1: legs 5-29 | 60-84
    mask[20:41, 85:105] = 0                       # pocket 2: legs 60-84 | 105-114
    mask[33:35, 30] = 255                         # a speck at the first leg's edge, rows above its bottom 40
    for k, col in enumerate(range(85, 90)):       # a side wall in pocket 2, its bottom rising a row a column
        mask[20:40 - k, col] = 255
    contact = np.zeros_like(mask)
    contact[32:42] = 255
    out = face.close_floor_contacts(mask, contact, 40, 2)
    assert np.array_equal(out, _reference_floor_closing(mask, contact, 40, 2))
    assert np.array_equal(out, face.close_floor_contacts(mask, contact, 40, 2, contact_index(contact)))
    for cols in (slice(32, 58), slice(92, 104)):
        # each pocket closed (a hole) and as tall as its legs: open down to row 39 or 40, the strip below
        assert not out[20:39, cols].any()
        assert out[41, cols].all()
    assert (rectangles.contours(out).parents != -1).sum() >= 2


def test_fast_helpers_equal_their_numpy_originals():
    rng = np.random.default_rng(3)
    for n in range(1, 30):
        for dtype in (np.float32, np.float64):
            v = np.round(rng.normal(2000.0, 300.0, size=n)).astype(dtype)
            assert stats.median(v) == float(np.median(v))
            # the very expression the fits wrote out before (k: a band of k σ)
            assert stats.robust_sigma(v) == 1.4826 * stats.median(np.abs(v - stats.median(v)))
            assert stats.robust_sigma(v, 3.0) == 3.0 * 1.4826 * stats.median(np.abs(v - stats.median(v)))
    for n in (1000, 1001, 3000):
        v = rng.normal(0.0, 5.0, size=n)
        assert stats.median(v) == float(np.median(v))
    for _ in range(200):
        pts = rng.integers(0, 4, size=(4, 2)).astype(np.float32)
        s, d = pts.sum(axis=1), pts[:, 1] - pts[:, 0]
        expected = np.array([pts[np.argmin(s)], pts[np.argmin(d)], pts[np.argmax(s)], pts[np.argmax(d)]])
        assert np.array_equal(rectangles.order_corners(pts), expected)
    borders = rectangles.contours(((rng.random((50, 80)) > 0.6) * 255).astype(np.uint8))
    found = borders.found
    lens, w, h = rectangles.bounding_sizes(found)
    assert borders.sizes is borders.sizes and all(np.array_equal(a, b) for a, b in zip(borders.sizes, (lens, w, h),
                                                                                       strict=True))
    assert [tuple(r[2:]) for r in map(cv2.boundingRect, found)] == list(zip(w.tolist(), h.tolist(), strict=True))
    assert lens.tolist() == [len(c) for c in found]


def test_top_edge_shift_measures_the_deck_underside_to_a_fraction_of_a_pixel():
    """Pairs are judged by their top heights within 10 mm, about one working pixel at 3 m: the hole's top edge
    comes from the mean edge row of its middle columns, not from the rectangle's corners."""
    mask = np.full((40, 60), 255, np.uint8)
    mask[21:35, 10:50] = 0                                  # a hole: first hole row 21, edge at 20.5
    mask[21, 30] = 255                                      # one ragged column
    rect = rectangles.Rect(np.array([[10.0, 19.5], [49.0, 19.5], [49.0, 34.5], [10.0, 34.5]]), True)
    shift = pockets.top_edge_shift(rect, mask)
    assert shift == pytest.approx(1.0 + 1.0 / 24.0, abs=1e-9)   # 24 middle columns, one a row lower
    exact = rectangles.Rect(np.array([[10.0, 20.5], [49.0, 20.5], [49.0, 34.5], [10.0, 34.5]]), True)
    mask[21, 30] = 0
    assert pockets.top_edge_shift(exact, mask) == 0.0


def test_despeckle_fills_the_pinholes_and_keeps_pockets_and_thin_boards():
    """A slice edge through a wall leaves thousands of pinholes, each a border to follow: they are filled. A
    pocket keeps its size and place, and a board one pixel high between a pocket and a gap above it stays (a full
    majority filter opened it and merged the two)."""
    rng = np.random.default_rng(5)
    mask = np.full((120, 200), 255, np.uint8)
    mask[rng.random((120, 200)) > 0.85] = 0                          # a wall cut by the slice edge: pinholes
    mask[40:90, 20:180] = 255                                         # a face ...
    mask[60:80, 40:90] = 0                                            # ... with a pocket
    mask[52:59, 100:150] = 0                                          # a gap above a second pocket,
    mask[60:80, 100:150] = 0                                          # one solid row (59) between them
    raw = rectangles.contours(mask).found
    clean = slicing.despeckle(mask)
    found = rectangles.contours(clean).found
    assert len(found) < len(raw) / 4
    assert np.all(clean[59, 101:149] == 255) and np.all(clean >= mask)
    holes = rectangles.find_rectangles(clean, 30, 10, 80, 40, holes_only=True)
    assert sum(abs(h.width_px - 50) <= 1 and abs(h.height_px - 20) <= 1 for h in holes) == 2   # both pockets


def test_slice_boxes_make_the_whole_image_masks_and_borders():
    """Made within the slice boxes (a random depth image of blobs and speckle, no-data holes, a far wall beyond
    the uint8 bins, an odd height that pads the blocks), each slice's mask, despeckled mask and borders are the
    whole image's."""
    rng = np.random.default_rng(11)
    z = np.zeros((237, 301), np.float32)
    for _ in range(12):
        y, x = rng.integers(0, 237), rng.integers(0, 301)
        z[y:y + rng.integers(5, 60), x:x + rng.integers(5, 90)] = rng.uniform(300.0, 4000.0)
    z += (rng.normal(0.0, 30.0, z.shape) * (z > 0)).astype(np.float32)
    z[rng.random(z.shape) > 0.95] = 0.0
    z[:4, :20] = 14000.0                                              # beyond 12.75 m (the last slice: whole image)
    starts = [1.0, 100.0, *np.arange(300.0, 4000.0, 100.0).tolist(), 13800.0]
    boxes = slicing.slice_boxes(z, starts, 400.0)
    masks = slicing.slice_masks(z, starts, 400.0, boxes)
    for z0, box, mask in zip(starts, boxes, masks, strict=True):
        whole = slicing.slice_mask(z, z0, 400.0)
        assert np.array_equal(mask, whole)
        grown = slicing.grown_box(box, mask.shape)
        slicing.despeckle_in_box(mask, grown)
        clean = slicing.despeckle(whole)
        assert np.array_equal(mask, clean)
        borders, ref = rectangles.contours(mask, grown), rectangles.contours(clean)
        assert np.array_equal(borders.parents, ref.parents) and len(borders.found) == len(ref.found)
        assert all(np.array_equal(a, b) for a, b in zip(borders.found, ref.found, strict=True))


def test_kiss_icp_refinement_coarse_to_fine_recovers_a_rough_pose():
    """kiss-icp from a rough pose ~30 mm and 2 deg off, on a noise-free dense cloud of the pallet's visible
    front: the coarse-then-fine templates land where the fine template alone does, near the true pose (the one
    40 mm voxel stage leaves ~5 mm along the face's edges, which the face alignment takes out)."""
    from appliance.estimator import refine
    pallet = epal()
    truth = PalletPose(120.0, 300.0, 2200.0, 6.0)
    dense = build_template(pallet, 10.0)
    cloud = dense.points[quality.facing_mask(dense, truth)] @ truth.rotation().T + truth.translation()
    rough = PalletPose(truth.x_mm + 25.0, truth.y_mm - 15.0, truth.z_mm + 10.0, truth.yaw_deg - 2.0)
    model, registrations = PalletModel.build(pallet), refine.Registrations()
    fine, coarse = model.icp_template, model.icp_coarse
    voxel = EstimatorSettings().icp_voxel_mm
    assert voxel == 40.0
    got = refine.refine_coarse_to_fine(fine.points[quality.facing_mask(fine, rough)],
                                       coarse.points[quality.facing_mask(coarse, rough)], cloud, rough, voxel, 30,
                                       registrations)
    alone = refine.refine(fine.points[quality.facing_mask(fine, rough)], cloud, rough, voxel, 30, registrations)
    assert math.dist((got.x_mm, got.y_mm, got.z_mm), (alone.x_mm, alone.y_mm, alone.z_mm)) < 1.0
    assert abs(got.yaw_deg - alone.yaw_deg) < 0.1
    for pose in (got, alone):
        err = math.dist((pose.x_mm, pose.y_mm, pose.z_mm), (truth.x_mm, truth.y_mm, truth.z_mm))
        assert err < 8.0 and abs(pose.yaw_deg - truth.yaw_deg) < 0.3, pose
    assert math.dist((rough.x_mm, rough.y_mm, rough.z_mm), (truth.x_mm, truth.y_mm, truth.z_mm)) > 25.0


def test_face_alignment_lattice_is_the_staggered_stride_pattern():
    from appliance.estimator.face_align import _lattice
    rows, cols = np.ogrid[:48, :85]
    for stride in (1, 2, 3, 7):
        assert np.array_equal(_lattice(stride, 48, 85), (rows + cols) % stride == 0)
        assert not _lattice(stride, 48, 85).flags.writeable


def test_face_alignment_moves_only_as_far_as_its_count_tells_shifts_apart():
    """A shift within TIE_MISSES of the fewest misses fits as well: the nearest of them to the current pose is
    taken (the real ToF's frame 15, whose lateral count, one miss under a plateau 18 mm wide, had moved it 8 mm)."""
    from appliance.estimator.face_align import TIE_MISSES, _best_shift
    frame15 = np.array([24, 25, 26, 26, 25, 23, 23, 20, 20, 19, 20, 19, 19, 19, 19, 19, 19, 19, 19, 19, 18, 21, 24,
                        27, 31])
    assert TIE_MISSES >= 1
    assert _best_shift(frame15, 12.0) == 12                     # the current pose is within one miss: kept
    assert _best_shift(frame15, 12.0, tie=0) == 20              # the plain minimum, 8 shifts away
    # a clear minimum is taken from anywhere; outside the tie band the pose moves to the band's nearest edge
    clear = np.array([90, 80, 60, 40, 21, 20, 22, 41, 60, 80, 90])
    assert _best_shift(clear, 5.0) == 5 and _best_shift(clear, 0.0) == 4 and _best_shift(clear, 10.0) == 6
    assert _best_shift(np.array([50, 40, 30, 20, 10, 30]), 0.0) == 4
