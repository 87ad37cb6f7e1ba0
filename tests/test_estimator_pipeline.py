"""The whole estimator on bad input, on simulated D415 frames with ground truth, and on the real ToF recording."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from appliance.estimator import Estimator, front_view
from appliance.estimator.model import PalletModel
from appliance.geometry import CameraPose, Mount, PalletPose, d415_intrinsics
from appliance.pallet_types import custom, epal
from drivers.base import Frame
from drivers.simulator import SimulatedD415
from tests.conftest import untimed_estimator

ROOT = Path(__file__).resolve().parents[1]
TOF = ROOT.parent / "shared" / "data" / "real-tof-plastic-pallet"
INTR = d415_intrinsics()
#: the steps' model of the EPAL, for the tests of single steps
EPAL = PalletModel.build(epal())


MOUNT = Mount(600.0, -3.0, 0.0)


def frame(depth: np.ndarray, scale: float = 0.001) -> Frame:
    return Frame(depth, scale, INTR, 0.0, 0, MOUNT)


@pytest.mark.parametrize("depth, reason", [
    (np.zeros((480, 848), np.uint16), "no_depth"),
    (np.zeros((240, 424), np.uint16), "wrong_size"),
    (np.full((480, 848), np.nan, np.float32), "bad_input"),      # a Frame's depth is uint16 (drivers.base)
    (np.zeros((480, 848, 3), np.uint16), "wrong_size"),
    (np.zeros((480, 848), np.int8), "bad_input"),
])
def test_bad_input_is_not_found_with_a_reason(depth, reason):
    m = Estimator().estimate(frame(depth), MOUNT)
    assert not m.found and not m.accepted and m.reason == reason and m.pallet is None


def test_garbage_and_hole_riddled_depth_never_raise():
    rng = np.random.default_rng(3)
    est = Estimator()
    garbage = rng.integers(0, 65535, (480, 848), dtype=np.uint16)
    m = est.estimate(frame(garbage), MOUNT)
    assert not m.accepted and m.reason != "internal_error"
    holey = rng.uniform(500, 4000, (480, 848)).astype(np.uint16)
    holey[rng.random((480, 848)) < 0.3] = 0
    m = est.estimate(frame(holey), MOUNT)
    assert not m.accepted and m.reason != "internal_error"
    assert est.estimate(object(), MOUNT).reason == "bad_input"


simulator = pytest.importorskip("drivers.simulator", reason="drivers.simulator (simulated D415) not installed")


def _truth(gt):
    return next(p for p in gt["pallets"] if p["target"])


@pytest.mark.parametrize("scenario, ptype", [("floor", "epal"), ("long", "epal-long")])
def test_simulated_frames_are_found_accurately(scenario, ptype):
    """Seeds not used for tuning; loose bounds so the test checks the chain, the evaluation checks targets."""
    from appliance.pallet_types import builtin
    src = simulator.SimulatedD415(scenario, seed=913, n_frames=6)
    est = Estimator(untimed_estimator(), pallet=builtin(ptype))
    accepted = 0
    with src:
        for f in src:
            m = est.estimate(f, f.mount)
            if m.accepted:
                accepted += 1
                t, p = _truth(f.ground_truth), m.pallet
                assert math.dist((p.x_mm, p.y_mm, p.z_mm), (t["x_mm"], t["y_mm"], t["z_mm"])) < 50.0
                assert abs(p.yaw_deg - t["yaw_deg"]) < 3.0
    assert accepted >= 3


def test_empty_scenes_are_never_accepted():
    est = Estimator(untimed_estimator())
    with simulator.SimulatedD415("empty", seed=77, n_frames=6) as src:
        assert not any(est.estimate(f, f.mount).accepted for f in src)


def test_replay_prints_only_json_lines(tmp_path):
    rec = tmp_path / "rec"
    simulator.write_recording("floor", 3, 5, rec)
    out = subprocess.run([sys.executable, "-m", "appliance.cli", "replay", str(rec)], cwd=ROOT,
                         capture_output=True, text=True, timeout=120, check=True)
    lines = [json.loads(x) for x in out.stdout.splitlines()]
    assert [x["frame"] for x in lines] == [0, 1, 2]
    for x in lines:
        assert {"frame", "timestamp_ms", "found", "accepted", "pallet", "quality", "pallets_seen", "reason",
                "latency_ms"} <= set(x)
    ev = subprocess.run([sys.executable, "-m", "appliance.cli", "evaluate", str(rec), "--json"], cwd=ROOT,
                        capture_output=True, text=True, timeout=120, check=True)
    metrics = json.loads(ev.stdout)
    assert metrics["frames"] == 3 and metrics["frames_with_pallet"] == 3


@pytest.mark.skipif(not TOF.is_dir(), reason=f"real ToF recording not present at {TOF}")
def test_real_tof_plastic_pallet_does_not_crash_and_pockets_are_plausible():
    """Plastic 1000 mm face, three runners, openings 340 wide, deck underside at 125 (README geometry). A pocket
    that runs off the image (frame 45, its pallet at 33° at the image's right edge) shows only part of its width,
    and is not held to it. The front view measures an opening by its cells behind the face plane's band: the first
    band · tan |yaw| of it (the tunnel's near side wall, which the rays meet within the band) reads as face, so a
    turned pallet's openings are held to that much less (frame 55, turned −38.5° at 1.9 m: 270 mm)."""
    from drivers.folder import FolderSource
    pallet = custom("plastic-1000", 1000.0, 150.0, 1200.0, [(0, 100), (440, 560), (900, 1000)], 125.0)
    est = Estimator(untimed_estimator(), pallet=pallet)
    with FolderSource(TOF) as src:
        results = [est.estimate(f, f.mount) for f in src]
    assert len(results) == 59
    assert all(m.reason != "internal_error" for m in results)
    checked = 0
    for m in results:
        if m.found and m.target is not None:
            for pocket in (m.target.pair.left, m.target.pair.right):
                u, v = pocket.rect.corners[:, 0], pocket.rect.corners[:, 1]
                if u.min() < 0 or v.min() < 0 or u.max() > 176 or v.max() > 132:
                    continue
                near_wall = front_view.band_mm(float(pocket.centre[2])) * math.tan(math.radians(abs(pocket.yaw_deg)))
                assert abs(pocket.width_mm - (340.0 - near_wall)) <= 50.0
                checked += 1
    assert checked >= 100                          # 109 of the 114 pockets of the 57 frames found


@pytest.mark.skipif(not TOF.is_dir(), reason=f"real ToF recording not present at {TOF}")
def test_real_tof_plastic_pallet_is_accepted_by_the_sensor_aware_gate():
    """The ToF recording with the README's config (its custom type, the floor found in the image, 5 m range):
    the thesis' Q stays at 0.2-0.5 on all of it (its template's top deck and pocket walls are seen at grazing
    incidence by a 176 x 132 sensor), the sensor-aware gate accepts every frame whose pallet is within the
    working yaw range, and a group of 8 frames taken at one place repeats to a few mm. Regression numbers of the
    commit that introduced the gate: 39 of 59 accepted (0 before); the rejections were 10 frames with no pocket
    pair and 10 whose pallet stands at 17-23 deg, beyond the then max_yaw_deg = 15 (at today's 25: 50 accepted,
    the 9 others without a pocket pair)."""
    from appliance.settings import EstimatorSettings
    from drivers.folder import FolderSource
    pallet = custom("plastic-1000", 1000.0, 150.0, 1200.0, [(0, 100), (440, 560), (900, 1000)], 125.0)
    # the frame time budget off: the count must not depend on the test machine's load (the ToF frames run the
    # front-view search, the step the budget cuts; a loaded CI machine cut one)
    est = Estimator(EstimatorSettings(max_range_mm=5000.0, frame_budget_ms=0.0), pallet)
    with FolderSource(TOF) as src:
        results = [est.estimate(f, None) for f in src]
    accepted = [m for m in results if m.accepted]
    assert len(accepted) >= 50
    assert all(m.quality.sensor_q > 0.5 for m in accepted)
    # the thesis' Q would have accepted three of them: frames 4 and 32 (0.51) and 54 (0.52: at 26 deg the template
    # is seen least edge-on)
    assert sum(m.quality.q >= 0.5 for m in accepted) <= 3
    # frame 40 levelled by its own floor fit (the replay's median floor accepts it): found through its view cut by
    # the image's bottom edge (front_view.in_view_scores) and rejected by the gate
    assert {m.reason for m in results if not m.accepted} <= {"no_pockets", "yaw_limit", "low_quality"}
    assert [i for i, m in enumerate(results) if m.reason == "low_quality"] in ([], [40])
    still = np.array([[m.pallet.x_mm, m.pallet.y_mm, m.pallet.z_mm, m.pallet.yaw_deg]
                      for m in results[20:28] if m.accepted])
    assert len(still) == 8
    spread = still.max(axis=0) - still.min(axis=0)
    # yaw: 0.23 deg with 400 mm slices, 0.31 with the 530 mm ones max_yaw_deg = 25 gives this type; each frame
    # levelled by its own floor fit here (the replay's median of 15 fits, the product's path, spreads 0.18 deg)
    assert (spread[:3] <= 5.0).all() and spread[3] <= 0.35


@pytest.mark.skipif(not TOF.is_dir(), reason=f"real ToF recording not present at {TOF}")
def test_real_tof_pallets_turned_past_the_searched_yaw_are_found_by_the_front_views_turned_planes():
    """Frames 45 and 56 of the real ToF recording show the plastic pallet turned 33-34°: the search is sized for
    ``search_yaw_deg`` (25°), and the front view's planes there refine to 29-32° and the face matches 0.75-0.77,
    under ``MIN_MATCH``, so they were no pallet (``no_pockets``). The planes turned beyond it up to
    ``max_yaw_deg`` (45°), searched where nothing else was found, match: found and accepted at 33-34°. With
    ``max_yaw_deg`` = 25 (no turned planes, and the gate at 25°) frame 56 is not found (45, levelled by its own
    floor fit as here, is found by the search within the range too and rejected as ``yaw_limit``; with the
    replay's median floor of the frames before, as ``tests/test_real_recordings.py`` counts them, it is not, nor
    frame 40 at 38°, which the turned planes find)."""
    from appliance.settings import EstimatorSettings
    from drivers.folder import FolderSource
    pallet = custom("plastic-1000", 1000.0, 150.0, 1200.0, [(0, 100), (440, 560), (900, 1000)], 125.0)
    with FolderSource(TOF) as src:
        frames = [f for i, f in enumerate(src) if i in (45, 56)]
    settings = EstimatorSettings(max_range_mm=5000.0, frame_budget_ms=0.0)
    for f in frames:
        m = Estimator(settings, pallet).estimate(f, None)
        assert m.accepted and 30.0 < abs(m.pallet.yaw_deg) < 40.0, (f.frame_number, m.reason)
    narrow = EstimatorSettings(max_range_mm=5000.0, frame_budget_ms=0.0, max_yaw_deg=25.0)
    assert Estimator(narrow, pallet).estimate(frames[0], None).reason == "yaw_limit"
    assert not Estimator(narrow, pallet).estimate(frames[1], None).found


@pytest.mark.skipif(not TOF.is_dir(), reason=f"real ToF recording not present at {TOF}")
def test_real_tof_pallet_turned_past_the_fan_is_matched_in_the_own_pass():
    """Frame 55 of the real ToF recording: the pallet turned −38° at 1.9 m, a solid's own plane refined to −29°
    8 ms into the front view, the face under MIN_MATCH on it. The own pass of a frame whose last passes may search
    turned planes matches that solid's turned planes at once (find_pallets' ``turned_seen``): found there, not
    only in the wide pass ~100 ms on, which a frame budget never reaches."""
    from appliance.estimator import front_view
    from appliance.estimator.context import FrameContext
    from appliance.estimator.deadline import Deadline
    from appliance.settings import EstimatorSettings
    from drivers.folder import FolderSource
    pallet = custom("plastic-1000", 1000.0, 150.0, 1200.0, [(0, 100), (440, 560), (900, 1000)], 125.0)
    with FolderSource(TOF) as src:
        frame = next(f for i, f in enumerate(src) if i == 55)
    est = Estimator(EstimatorSettings(max_range_mm=5000.0, frame_budget_ms=0.0), pallet)
    ctx = FrameContext(frame, est.timings, None, deadline=Deadline(0.0))
    assert est._level(ctx, None)
    est._slice(ctx)

    def own_pass(turned: list | None) -> list:
        views, seen, found = front_view.FaceViews([est.model]), [], []
        for sl in [*ctx.slices[::2], *ctx.slices[1::2]]:
            boxes = views.face_boxes(sl.borders, ctx.view, sl.z0, est.model, est.settings)
            found += front_view.find_pallets(ctx.view, sl.mask, sl.z0, est.model, est.settings, boxes, seen,
                                             views=views, turned_seen=turned)
        return found

    assert not own_pass(None)
    found = own_pass([])
    assert found and all(30.0 < abs(p.left.yaw_deg) < 45.0 for p in found)


def test_simulated_pallets_turned_past_the_searched_yaw_are_found_and_accurate():
    """The ``turned`` scenario (an EPAL turned 25-45°, d415-real depth): the search is sized for
    ``search_yaw_deg`` (25°) and finds them, mostly through the plane refinement and where that falls short
    through the front view's turned planes; accepted up to the default ``max_yaw_deg`` (45°) at their pose
    (docs/tuning.md: position p95 4.7-7.1 mm, yaw p95 0.33-0.76° over 160 such frames), not by a 25° gate.
    Seed 905's six frames stand at 25-45°, five beyond 28°."""
    from appliance.metrics import pose_error, target_of
    from appliance.settings import EstimatorSettings

    with SimulatedD415("turned", seed=905, n_frames=6, noise="d415-real") as src:
        frames = list(src)
    wide = Estimator(EstimatorSettings(frame_budget_ms=0.0))
    narrow = Estimator(EstimatorSettings(frame_budget_ms=0.0, max_yaw_deg=25.0))
    for f in frames:
        truth = target_of(f.ground_truth)
        assert abs(truth["yaw_deg"]) >= 25.0
        m = wide.estimate(f, f.mount)
        assert m.accepted, (f.frame_number, m.reason)
        err_mm, err_deg = pose_error(m.pallet.to_dict(), truth)
        assert err_mm < 20.0 and err_deg < 1.5, (f.frame_number, err_mm, err_deg)
        if abs(truth["yaw_deg"]) > 28.0:                     # beyond a 25° gate and its margin
            assert not narrow.estimate(f, f.mount).accepted


def test_ground_truth_target_follows_the_forward_rule_the_estimator_uses():
    """Rack scenes: the ground-truth target is the wholly visible pallet nearest the forward axis (level x)."""
    from appliance.geometry import camera_to_level_pose
    from appliance.settings import TargetSettings
    from drivers.simulator.scenarios import ScenarioPlayer, target_pallet
    player = ScenarioPlayer("rack", 4, INTR, 30.0)
    moved = 0
    for i in range(30):
        shot = player.shot(i)
        chosen = target_pallet(shot.scene, shot.mount, INTR)
        gt = simulator.SimulatedD415("rack", seed=4).frame(i).ground_truth if i < 3 else None
        if gt is not None:
            t = next(p for p in gt["pallets"] if p["target"])
            lv = camera_to_level_pose(CameraPose(t["x_mm"], t["y_mm"], t["z_mm"], t["yaw_deg"]), shot.mount)
            assert lv.x_mm == pytest.approx(chosen.pose.x_mm, abs=0.01)
        assert TargetSettings().rule == "forward"
        visible = [p for p in shot.scene.pallets if abs(p.pose.x_mm) < abs(chosen.pose.x_mm)]
        moved += not chosen.target
        # Anything nearer the axis than the chosen pallet is not wholly in the image.
        from drivers.simulator.scenarios import _face_in_image
        assert not any(_face_in_image(p, shot.mount, INTR) for p in visible)
    assert moved < 30


def test_inspect_writes_a_readable_overlay(tmp_path):
    import cv2
    rec = tmp_path / "rec"
    simulator.write_recording("floor", 2, 9, rec)
    out = tmp_path / "overlay.png"
    subprocess.run([sys.executable, "-m", "appliance.cli", "inspect", str(rec), "--frame", "1", "--out", str(out)],
                   cwd=ROOT, capture_output=True, text=True, timeout=120, check=True)
    img = cv2.imread(str(out))
    assert img is not None and img.shape[1] == 848 and img.shape[0] > 480 + 100   # picture + text panel


def test_inspect_of_a_missing_frame_says_so(tmp_path):
    rec = tmp_path / "rec"
    simulator.write_recording("floor", 1, 9, rec)
    r = subprocess.run([sys.executable, "-m", "appliance.cli", "inspect", str(rec), "--frame", "5", "--out",
                        str(tmp_path / "x.png")], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "no frame 5" in r.stderr


def _level_truth(frame):
    from appliance.geometry import camera_to_level_pose
    t = _truth(frame.ground_truth)
    return camera_to_level_pose(CameraPose(t["x_mm"], t["y_mm"], t["z_mm"], t["yaw_deg"]), frame.mount)


@pytest.mark.parametrize("scenario, seeds", [("floor", (11, 12, 13)), ("rack", (11, 12, 13)), ("long", (11, 12))])
def test_noise_free_renders_give_the_height_within_a_millimetre(scenario, seeds):
    """Without sensor noise the height (level y) of every accepted pallet is within 1 mm of the truth (the
    per-run height bias of the ICP-only chain was ±6 mm); lateral position within 2 mm."""
    from appliance.pallet_types import builtin
    est = Estimator(untimed_estimator(), pallet=builtin("epal-long" if scenario == "long" else "epal"))
    checked = 0
    for seed in seeds:
        with simulator.SimulatedD415(scenario, seed=seed, n_frames=3, noise=False) as src:
            for f in src:
                m = est.estimate(f, f.mount)
                if not m.accepted:
                    continue
                t, p = _level_truth(f), m.target.pose
                assert abs(p.y_mm - t.y_mm) < 1.0, (seed, f.frame_number, p, t)
                assert abs(p.x_mm - t.x_mm) < 2.0, (seed, f.frame_number, p, t)
                checked += 1
    assert checked >= 2 * len(seeds)


def test_noise_free_height_without_the_floor_prior_is_within_a_millimetre():
    """The edges alone (floor snap off, as in a rack) put a floor pallet within 1 mm of its true height."""
    est = Estimator(untimed_estimator(floor_snap_mm=0.0))
    checked = 0
    with simulator.SimulatedD415("floor", seed=21, n_frames=4, noise=False) as src:
        for f in src:
            m = est.estimate(f, f.mount)
            if m.accepted:
                assert abs(m.target.pose.y_mm - _level_truth(f).y_mm) < 1.0
                checked += 1
    assert checked >= 3


def test_face_alignment_pulls_a_shifted_pose_back_and_the_floor_prior_snaps_only_near_the_floor():
    from appliance.estimator import face_align
    from appliance.estimator.level import level_frame, sanitize_depth
    from appliance.geometry import PalletPose
    f = simulator.SimulatedD415("floor", seed=31, n_frames=1, noise=False).frame(0)
    view = level_frame(sanitize_depth(f.depth, f.depth_scale_m), f.intrinsics, f.mount, floor_known=True)
    t = _level_truth(f)
    off = PalletPose(t.x_mm + 7.0 * math.cos(math.radians(t.yaw_deg)), t.y_mm - 6.0,
                     t.z_mm - 7.0 * math.sin(math.radians(t.yaw_deg)), t.yaw_deg)
    pose, used = face_align.align(view, off, EPAL, sigma_mm=1.0)
    assert used > 100
    # The height from the off-face pixels alone (face_align.ONE_SIDED_HEIGHT, for a stereo camera's fattened
    # pocket edges): a third of a pixel at 2.8 m (4.5 mm) where both counts gave 1 mm.
    assert abs(pose.y_mm - t.y_mm) < 2.0 and math.hypot(pose.x_mm - t.x_mm, pose.z_mm - t.z_mm) < 1.0
    snapped = face_align.floor_prior(view, off, EPAL)
    assert snapped.y_mm == pytest.approx(f.mount.height_mm - 50.0)
    lifted = PalletPose(t.x_mm, t.y_mm - 300.0, t.z_mm, t.yaw_deg)       # 30 cm up: a rack level, not the floor
    assert face_align.floor_prior(view, lifted, EPAL) == lifted
    assert face_align.floor_prior(view, off, EPAL, snap_mm=0.0) == off


@pytest.mark.parametrize("scenario", ["floor", "rack"])
def test_walls_yaw_of_noise_free_frames_matches_the_truth(scenario):
    """The walls along the depth axis (side face, pocket side walls) ask for no correction at the true pose and
    turn a pose turned by ±1° back; on racks the front beam, which hides the pockets' walls from a camera below
    and is not in the model, must not tilt them (it did, 2–10°, before the rays were cast against the
    pallet and the first band was drawn around the cast walls)."""
    from appliance.estimator import walls
    from appliance.geometry import PalletPose
    seen = turned = 0
    for view, t in _noise_free_views(scenario, 151, 12):
        at_truth = walls.wall_yaw(view, t, EPAL)
        if at_truth is None:
            continue
        seen += 1
        assert abs(at_truth[0]) < 0.05 and 0.0 < at_truth[1] < 1.0 and at_truth[2] >= walls.MIN_POINTS, at_truth
        for turn in (-1.0, 1.0):
            corr = walls.wall_yaw(view, PalletPose(t.x_mm, t.y_mm, t.z_mm, t.yaw_deg + turn), EPAL)
            if corr is not None:           # a few wall pixels at the truth may be too few at a turned pose
                turned += 1
                assert abs(corr[0] + turn) < 0.1, (turn, corr)
    assert seen >= 8 and turned >= 2 * seen - 3


def test_pocket_top_edges_turn_a_yaw_error_back(monkeypatch):
    """Noise-free loaded floor pallets (a load hides the deck): the pockets' top edges, read as the last face row
    per column, bound the yaw; at the truth they say ~0 within their σ, and a pose turned by ±1° is turned back.
    (The bounds alone: a real camera's edge jitter, EDGE_JITTER_PX, only widens the σ, checked last.)"""
    from appliance.estimator import pocket_tops
    jitter = pocket_tops.EDGE_JITTER_PX
    monkeypatch.setattr(pocket_tops, "EDGE_JITTER_PX", 0.0)
    seen = turned = 0
    for view, t in _noise_free_views("loaded", 150, 10):
        at_truth = pocket_tops.pocket_top_yaw(view, t, EPAL)
        if at_truth is None:
            continue
        seen += 1
        assert abs(at_truth[0]) < max(0.1, 2.0 * at_truth[1]) and at_truth[1] > 0, at_truth
        for turn in (-1.0, 1.0):
            corr = pocket_tops.pocket_top_yaw(view, PalletPose(t.x_mm, t.y_mm, t.z_mm, t.yaw_deg + turn), EPAL)
            if corr is not None and corr[1] < 0.2:        # where the edges cross enough pixel rows to tell
                turned += 1
                assert abs(corr[0] + turn) < 0.2, (turn, corr)
    assert seen >= 8 and turned >= 8
    monkeypatch.setattr(pocket_tops, "EDGE_JITTER_PX", jitter)
    wide = pocket_tops.pocket_top_yaw(view, t, EPAL)
    assert wide is None or (wide[0] == pytest.approx(at_truth[0]) and wide[1] > at_truth[1])
    below = pocket_tops.pocket_top_yaw(view, PalletPose(t.x_mm, -800.0, t.z_mm, t.yaw_deg), EPAL)
    assert below is None                                   # a camera below the edges: no depth step to read


def test_yaw_consensus_keeps_the_sensors_that_agree():
    """The combination drops the sensor that disagrees grossly (AGREE_SIGMAS, 5 σ) with the rest — also the face
    plane, the noisiest at range (the old gate around the face threw the walls and the deck away exactly when the
    face was 2° off) — and of two that disagree the face's is kept unless the other is OVERRIDE_RATIO times more
    precise; a smaller disagreement is averaged by the variances (the sensors' σ are too small, not their
    values wrong)."""
    from appliance.estimator.side_face import face_yaw_sigma_deg, fused
    assert fused([(5.0, 0.7), (0.05, 0.15), (-0.05, 0.12)])[0] == pytest.approx(0.0, abs=0.03)
    assert fused([(0.0, 0.5), (3.0, 0.2), (0.1, 0.2)])[0] == pytest.approx(0.08, abs=0.03)
    assert fused([(0.0, 0.2), (2.0, 0.2)])[0] == 0.0
    assert fused([(0.0, 0.7), (4.0, 0.15)])[0] == 4.0
    assert fused([(0.0, 0.7), (4.0, 0.3)])[0] == 0.0
    assert fused([(0.0, 0.7), (2.6, 0.15)])[0] == pytest.approx(2.6 * 0.7**2 / (0.7**2 + 0.15**2))
    assert fused([(0.0, 0.3), (0.3, 0.3)])[0] == pytest.approx(0.15)
    # the face's σ counts noise cells: points a cell apart are independent, a pixel apart they are not
    assert face_yaw_sigma_deg(1300, 20.0, EPAL, stride_px=1) > 2.0 * face_yaw_sigma_deg(1300, 20.0, EPAL,
                                                                                        stride_px=10)


def _noise_free_views(scenario: str, seed: int, n: int):
    """(level view, level-frame truth of the target) of noise-free simulator frames, the mount known."""
    from appliance.estimator.level import level_frame, sanitize_depth
    with simulator.SimulatedD415(scenario, seed=seed, n_frames=n, noise=False) as src:
        for f in src:
            yield (level_frame(sanitize_depth(f.depth, f.depth_scale_m), f.intrinsics, f.mount, floor_known=True),
                   _level_truth(f))


def test_deck_edges_place_samples_by_their_rays_not_their_depth():
    """A depth error that changes down the image (here 0.5 mm per row, ~20 mm over the deck: the size of the
    D415's correlated ripples at 2.5 m) moves points along their rays, so sideways off the image centre by a
    different amount at each row of the deck: samples placed by their measured depth tilted the edges by up to
    0.32°; placed where their rays meet the deck plane they keep the true yaw."""
    from appliance.estimator import deck_edges
    from appliance.estimator.level import level_frame, sanitize_depth
    seen = 0
    with simulator.SimulatedD415("floor", seed=150, n_frames=8, noise=False) as src:
        for f in src:
            d = sanitize_depth(f.depth, f.depth_scale_m)
            ramp = (np.arange(d.shape[0], dtype=np.float32)[:, None] - np.float32(f.intrinsics.cy)) * np.float32(0.5)
            view = level_frame(np.where(d > 0, d + ramp, 0).astype(np.float32), f.intrinsics, f.mount,
                               floor_known=True)
            at_truth = deck_edges.deck_yaw(view, _level_truth(f), EPAL)
            if at_truth is None:
                continue
            seen += 1
            assert abs(at_truth[0]) < 0.1, at_truth
    assert seen >= 6


def _rack_frames_with_neighbours(est: Estimator):
    """(frame, measurement, accepted neighbours) of the rack frames (seed 5) where the target and a neighbour
    were accepted."""
    with simulator.SimulatedD415("rack", seed=5, n_frames=6) as src:
        for f in src:
            m = est.estimate(f, f.mount)
            others = [c for c in m.candidates if c.accepted and c is not m.target]
            if m.accepted and others:
                yield f, m, others


def test_focus_finishes_the_tracked_pallet_instead_of_the_rule_choice():
    """Rack scenes with neighbours: given a focus at a neighbour (what the pipeline passes for a tracked
    target), that neighbour becomes the finished, accepted target; without one the forward rule chooses."""
    est = Estimator(untimed_estimator())
    switched = 0
    for f, m, others in _rack_frames_with_neighbours(est):
        other = others[0].pose
        m2 = est.estimate(f, f.mount, focus=other)
        assert m2.accepted
        assert math.hypot(m2.target.pose.x_mm - other.x_mm, m2.target.pose.z_mm - other.z_mm) < 100.0
        assert math.hypot(m2.target.pose.x_mm - m.target.pose.x_mm,
                          m2.target.pose.z_mm - m.target.pose.z_mm) > 300.0
        # a focus far from every pallet falls back to the rule
        far = type(other)(other.x_mm + 5000.0, other.y_mm, other.z_mm, other.yaw_deg)
        m3 = est.estimate(f, f.mount, focus=far)
        assert m3.target.pose.x_mm == pytest.approx(m.target.pose.x_mm, abs=1e-6)
        switched += 1
    assert switched >= 3


def test_a_seeded_frame_registers_from_the_seed_and_never_accepts_where_no_pallet_is():
    """A tracking frame (seeds: where the tracker predicts the pallets) searches no depth slice; from a seed
    20 mm and 1° off the truth the pose comes back to within the full search's accuracy, a seed in an empty
    scene or 400 mm beside the pallet is not accepted, and a seed out of view says so."""
    from appliance.geometry import camera_to_level_pose
    est = Estimator(untimed_estimator())
    searched = []
    orig = est._pockets

    def count(ctx, sl):
        searched.append(sl.z0)
        return orig(ctx, sl)
    est._pockets = count
    checked = 0
    with simulator.SimulatedD415("floor", seed=914, n_frames=5) as src:
        for f in src:
            full = est.estimate(f, f.mount)
            if not full.accepted:
                continue
            truth = camera_to_level_pose(CameraPose(**{k: _truth(f.ground_truth)[k] for k in
                                                        ("x_mm", "y_mm", "z_mm", "yaw_deg")}), f.mount)
            searched.clear()
            seed = type(truth)(truth.x_mm + 20.0, truth.y_mm - 15.0, truth.z_mm + 20.0, truth.yaw_deg + 1.0)
            m = est.estimate(f, f.mount, focus=seed, seeds=[seed])
            assert not searched and m.accepted and m.found and m.target.pair is None
            p = m.target.pose
            assert math.dist((p.x_mm, p.y_mm, p.z_mm), (truth.x_mm, truth.y_mm, truth.z_mm)) < 15.0
            assert abs(p.yaw_deg - truth.yaw_deg) < 1.5
            beside = type(truth)(truth.x_mm + 400.0, truth.y_mm, truth.z_mm, truth.yaw_deg)
            assert not est.estimate(f, f.mount, seeds=[beside]).accepted
            behind = type(truth)(truth.x_mm, truth.y_mm, -truth.z_mm, truth.yaw_deg)
            m = est.estimate(f, f.mount, seeds=[behind])
            assert not m.found and m.reason == "not_in_view"
            checked += 1
            with simulator.SimulatedD415("empty", seed=914, n_frames=1) as empty:
                for e in empty:
                    m = est.estimate(e, e.mount, seeds=[seed])
                    assert not m.accepted and not m.found
    assert checked >= 3


def test_a_tracking_frame_measures_the_tracked_target_or_nothing():
    """In a rack, a tracking frame whose target seed fails but whose neighbour's passes must not hand the
    neighbour over as the target (the pipeline searches in full when a tracking frame is not accepted)."""
    est = Estimator(untimed_estimator())
    checked = 0
    for f, m, others in _rack_frames_with_neighbours(est):
        both = est.estimate(f, f.mount, focus=m.target.pose, seeds=[others[0].pose, m.target.pose])
        assert both.accepted and both.pallets_seen == 2
        assert math.hypot(both.target.pose.x_mm - m.target.pose.x_mm,
                          both.target.pose.z_mm - m.target.pose.z_mm) < 30.0
        alone = est.estimate(f, f.mount, focus=m.target.pose, seeds=[others[0].pose])
        assert not alone.accepted and alone.found and alone.reason == "target_lost"
        checked += 1
    assert checked >= 3


def test_every_reported_candidate_has_been_through_the_quality_gate():
    """The likely target of several candidates is gated only after its finishing steps; every candidate a
    measurement reports — the target, the neighbours, one that was the likely target but not chosen — has been
    judged, and an accepted one passed the gate (Q above τ), in a pocket-search and in a tracking frame."""
    est = Estimator(untimed_estimator())
    tau = est.settings.quality_threshold
    checked = 0
    for f, m, others in _rack_frames_with_neighbours(est):
        seeds = [others[0].pose, m.target.pose]
        seeded = est.estimate(f, f.mount, focus=m.target.pose, seeds=seeds)
        # a tracked target far from both (none finished: the likely one is judged all the same)
        far = type(m.target.pose)(m.target.pose.x_mm + 5000.0, m.target.pose.y_mm, m.target.pose.z_mm, 0.0)
        lost = est.estimate(f, f.mount, focus=far, seeds=seeds)
        assert lost.reason == "target_lost"
        for meas in (m, est.estimate(f, f.mount, focus=others[0].pose), seeded, lost):
            assert meas.pallets_seen >= 2
            assert all(c.judged for c in meas.candidates)
            assert all(c.quality.q > tau for c in meas.candidates if c.accepted)
        checked += 1
    assert checked >= 3


def test_deck_edges_give_the_yaw_of_an_empty_floor_pallet_seen_from_above():
    """Noise-free floor frames (camera above the deck): at the true pose the deck edges ask for no correction, a
    pose turned by 1° is turned back, a pallet above the camera says nothing, and a load does not mislead it."""
    from appliance.estimator import deck_edges
    from appliance.geometry import PalletPose
    seen = 0
    for view, t in _noise_free_views("floor", 150, 8):
        at_truth = deck_edges.deck_yaw(view, t, EPAL)
        if at_truth is None:
            continue
        seen += 1
        assert abs(at_truth[0]) < 0.15 and 0.0 < at_truth[1] < 0.5
        for turn in (-1.0, 1.0):
            off = PalletPose(t.x_mm, t.y_mm, t.z_mm, t.yaw_deg + turn)
            corr = deck_edges.deck_yaw(view, off, EPAL)
            assert corr is not None and abs(corr[0] + turn) < 0.2, (turn, corr)
        above = PalletPose(t.x_mm, -200.0, t.z_mm, t.yaw_deg)      # level y is down: a pallet above the camera
        assert deck_edges.deck_yaw(view, above, EPAL) is None
    assert seen >= 5
    covered = [deck_edges.deck_yaw(view, t, EPAL) for view, t in _noise_free_views("loaded", 150, 4)]
    # a load may leave the deck's edges in view (narrower than the deck) or cover them; what is seen is right
    assert all(c is None or abs(c[0]) < 0.2 for c in covered), covered


def test_a_stack_is_forked_by_its_bottom_pallet():
    """Stacked EPALs (the warehouse ``stacked`` scenario): the faces one above the other are two candidates, not
    one merged pallet, and the accepted target is the bottom pallet (the ground truth's target), the top one still
    reported as seen."""
    from appliance.geometry import camera_to_level_pose
    est = Estimator(untimed_estimator())
    both = 0
    with simulator.SimulatedD415("stacked", seed=500, n_frames=4) as src:
        for f in src:
            m = est.estimate(f, f.mount)
            assert m.found and m.accepted
            truth = camera_to_level_pose(CameraPose(**{k: _truth(f.ground_truth)[k] for k in
                                                        ("x_mm", "y_mm", "z_mm", "yaw_deg")}), f.mount)
            p = m.target.pose
            assert math.dist((p.x_mm, p.y_mm, p.z_mm), (truth.x_mm, truth.y_mm, truth.z_mm)) < 30.0
            above = [c for c in m.candidates if c.accepted and c.pose.y_mm < p.y_mm - 100.0]
            both += bool(above)
    assert both >= 2


def test_the_upper_pallet_of_a_stack_is_not_the_target_while_its_bottom_pallet_is_unfound():
    """Stacked seed 2718 (d415-real), frame 27: the bottom pallet's pockets are in no slice (bitten by the floor's
    invalid pixels at 3 m), only the upper pallet is found; the pallet face under it (blocks on one plane, pockets
    open) makes it ``target_unclear`` instead of the upper pallet accepted as the target, which it was without
    the probe. Frame 0 (the bottom pallet found) is accepted on the ground truth's target."""
    from appliance.estimator import select
    from appliance.estimator.level import level_frame, sanitize_depth
    from appliance.geometry import camera_to_level_pose
    from appliance.settings import EstimatorSettings
    # at max_yaw_deg = 15 (Table A.1's slices, 400 mm): the 440 mm ones of the default 25 find frame 27's bottom
    # pallet's pockets, and the frame is what this test needs, a stack whose bottom no slice finds
    est = Estimator(EstimatorSettings(frame_budget_ms=0.0, max_yaw_deg=15.0))
    src = simulator.SimulatedD415("stacked", seed=2718, noise="d415-real")
    for i in (0, 27):
        f = src.frame(i)
        m = est.estimate(f, f.mount)
        truth = camera_to_level_pose(CameraPose(**{k: _truth(f.ground_truth)[k] for k in
                                                    ("x_mm", "y_mm", "z_mm", "yaw_deg")}), f.mount)
        if i == 0:
            assert m.accepted and abs(m.target.pose.y_mm - truth.y_mm) < 30
            view = level_frame(sanitize_depth(f.depth, f.depth_scale_m), f.intrinsics, f.mount, floor_known=True)
            assert not select.pallet_under(view, m.target.pose, est.pallet)          # the floor under it
            continue
        assert (m.found, m.accepted, m.reason) == (True, False, "target_unclear")
        upper = next(c for c in m.candidates if c.accepted)
        assert truth.y_mm - upper.pose.y_mm > 100.0                             # one pallet height higher
        under, select.pallet_under = select.pallet_under, lambda *a, **k: False
        try:
            wrong = est.estimate(f, f.mount)
        finally:
            select.pallet_under = under
        assert wrong.accepted and truth.y_mm - wrong.target.pose.y_mm > 100.0


def test_a_neighbour_is_not_the_target_while_a_face_nearer_the_axis_is_unconfirmed():
    """Rack seed 501 (d415), frame 1: the pallet on the forward axis has no pocket pair, only its neighbour has;
    the face beside the neighbour, nearer the axis, is probed and the pallet there found by its face alone
    (``Estimator._face_at``: the front view of that plane): accepted on the ground truth's target. Where that
    search finds nothing the frame is ``target_unclear`` (found, not accepted, the neighbour still seen); without
    the probe it accepted the neighbour. Frames 0 and 2 (the target's pockets found) are accepted on the target.
    No frame budget: what is searched must not depend on the machine's speed here."""
    from appliance.estimator import select
    from appliance.geometry import camera_to_level_pose
    from appliance.settings import EstimatorSettings
    est = Estimator(EstimatorSettings(frame_budget_ms=0.0))
    src = simulator.SimulatedD415("rack", seed=501)
    for i in (0, 1, 2):
        f = src.frame(i)
        m = est.estimate(f, f.mount)
        truth = camera_to_level_pose(CameraPose(**{k: _truth(f.ground_truth)[k] for k in
                                                    ("x_mm", "y_mm", "z_mm", "yaw_deg")}), f.mount)
        assert m.accepted and math.hypot(m.target.pose.x_mm - truth.x_mm, m.target.pose.z_mm - truth.z_mm) < 30
        if i != 1:
            continue
        assert m.pallets_seen == 2
        est._face_at = lambda *a, **k: None
        try:
            m = est.estimate(f, f.mount)
            assert (m.found, m.accepted, m.reason) == (True, False, "target_unclear") and m.pallets_seen == 1
            neighbour = next(c for c in m.candidates if c.accepted)
            assert abs(neighbour.pose.x_mm - truth.x_mm) > 500.0
        finally:
            del est._face_at
        probe, select.face_beside = select.face_beside, lambda *a, **k: None
        try:
            wrong = est.estimate(f, f.mount)
            assert wrong.accepted and abs(wrong.target.pose.x_mm - truth.x_mm) > 500.0
        finally:
            select.face_beside = probe


def test_a_dark_target_beside_a_lit_neighbour_is_found_by_the_probe(monkeypatch):
    """Dark seed 777 (d415-real), frame 0: the target, black plastic on the forward axis, has depth on part of
    its face only, and no slice finds its pockets; its wooden neighbour ~900 mm to the side is found. The face
    probe beside the neighbour sees the target's face in the measured depth (of the points with depth, those
    on one plane) and the front view finds the pallet there: accepted on the truth's target. Counting the
    unmeasured points against the face (``PROBE_SEEN_FRACTION`` 1), or probing the view whose holes the search
    filled from the farthest depth around them, sees no face and reported the neighbour."""
    from appliance.estimator import select
    from appliance.geometry import camera_to_level_pose
    f = simulator.SimulatedD415("dark", seed=777, noise="d415-real").frame(0)
    truth = camera_to_level_pose(CameraPose(**{k: _truth(f.ground_truth)[k] for k in
                                               ("x_mm", "y_mm", "z_mm", "yaw_deg")}), f.mount)

    def lateral_error(m) -> float:
        assert m.accepted
        return abs(m.target.pose.x_mm - truth.x_mm)

    assert lateral_error(Estimator(untimed_estimator()).estimate(f, f.mount)) < 30.0
    filled = Estimator(untimed_estimator())
    monkeypatch.setattr(filled, "_beside", lambda ctx, target, cands, margin: select.face_beside(
        ctx.view, target.pose, filled.model_of(target).pallet, filled.target,
        [p for c in cands for p in (c.pose, c.rough)], margin))
    assert lateral_error(filled.estimate(f, f.mount)) > 500.0
    monkeypatch.setattr(select, "PROBE_SEEN_FRACTION", 1.0)
    assert lateral_error(Estimator(untimed_estimator()).estimate(f, f.mount)) > 500.0


def test_two_pallets_equally_near_the_axis_are_a_tie_not_a_target():
    """Close seed 4242 (d415-real), frame 52: the truth's target stands 412 mm right of the axis, its neighbour
    413 mm left; both are found and accepted. Before the tie rule the estimator reported the left one (its pose
    2-3 mm nearer the axis), a wrong pallet by the truth; now the frame is target_unclear with both candidates,
    and with [estimator] tie_mm = 0 the rule picks one of the two again."""
    from appliance.settings import EstimatorSettings
    f = simulator.SimulatedD415("close", seed=4242, noise="d415-real").frame(52)
    m = Estimator(EstimatorSettings(frame_budget_ms=0.0)).estimate(f, f.mount)
    assert (m.found, m.accepted, m.reason) == (True, False, "target_unclear")
    assert {-4, 4} <= {round(c.pose.x_mm / 100) for c in m.candidates if c.accepted}
    picked = Estimator(EstimatorSettings(frame_budget_ms=0.0, tie_mm=0.0)).estimate(f, f.mount)
    assert picked.accepted and abs(abs(picked.target.pose.x_mm) - 415.0) < 30.0
