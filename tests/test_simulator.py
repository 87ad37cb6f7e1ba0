"""The simulated D415: real renders, no mocks. Noise statistics, stereo shadows, ground truth, determinism, CLI."""

from __future__ import annotations

import math
import time

import cv2
import numpy as np
import pytest

from appliance import cli
from appliance.geometry import (
    CameraPose,
    Intrinsics,
    Mount,
    PalletPose,
    camera_to_level_pose,
    d415_intrinsics,
    deproject_pixels,
    project_points,
    rot_y,
)
from appliance.pallet_types import builtin, epal
from appliance.settings import PUTAWAY_SCENARIOS, SCENARIOS, TYPE_SCENARIOS
from drivers.base import SourceError, StopKind
from drivers.folder import FolderSource
from drivers.simulator import Scene, SimulatedD415, apply_d415_noise, depth_rms_mm, render_depth_mm, shadow_band_px
from drivers.simulator.scenarios import MIXED_TYPES, ScenarioPlayer, ground_truth

INTR = d415_intrinsics(848, 480)
LEVEL = Mount(height_mm=0.0, pitch_deg=0.0, roll_deg=0.0)     # camera at the ground-frame origin
GT_KEYS = {"timestamp_ms", "scenario", "mount", "pallets"}
PALLET_KEYS = {"type", "x_mm", "y_mm", "z_mm", "yaw_deg", "target"}


def wall_scene(z_mm: float) -> Scene:
    """A wall filling the whole view, facing the camera at z."""
    scene = Scene(floor=False)
    scene.add_box((-50000.0, -50000.0, 0.0), (50000.0, 50000.0, 100.0), origin=(0.0, 0.0, z_mm))
    return scene


# --- pose helpers from the ground truth alone (independent of the scene internals) -----------------------------------


def face_plane(gt_pallet: dict, mount: Mount) -> tuple[np.ndarray, np.ndarray]:
    """Reference point and unit normal (pallet +z) of the pallet's front face, in the camera frame."""
    r_cam_level = mount.level_from_camera().T
    normal = r_cam_level @ rot_y(math.radians(gt_pallet["yaw_deg"])) @ np.array([0.0, 0.0, 1.0])
    ref = np.array([gt_pallet["x_mm"], gt_pallet["y_mm"], gt_pallet["z_mm"]])
    return ref, normal


def pallet_to_camera(points: np.ndarray, gt_pallet: dict, mount: Mount) -> np.ndarray:
    """Pallet-frame points (N, 3) → camera frame using only the ground truth and mount."""
    cam = CameraPose(gt_pallet["x_mm"], gt_pallet["y_mm"], gt_pallet["z_mm"], gt_pallet["yaw_deg"])
    level = camera_to_level_pose(cam, mount)
    pose = PalletPose(level.x_mm, level.y_mm, level.z_mm, level.yaw_deg)
    pts_level = points @ pose.rotation().T + pose.translation()
    return pts_level @ mount.level_from_camera()


def front_block_pixels(gt_pallet: dict, mount: Mount, intr: Intrinsics, shrink_mm: float = 25.0) -> list[np.ndarray]:
    """Per front block, the (u, v) pixels well inside its front face, from the truth's pose."""
    out = []
    ptype = builtin(gt_pallet["type"])
    for b in ptype.boxes:
        if b.part != "block" or b.lo[2] != 0.0:
            continue
        x0, y0, x1, y1 = b.lo[0] + shrink_mm, b.lo[1] + shrink_mm, b.hi[0] - shrink_mm, b.hi[1] - shrink_mm
        quad = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
        uv = project_points(intr, pallet_to_camera(quad, gt_pallet, mount))
        mask = np.zeros((intr.height, intr.width), np.uint8)
        cv2.fillConvexPoly(mask, np.round(uv).astype(np.int32), 1)
        v, u = np.nonzero(mask)
        out.append(np.stack([u, v], axis=1))
    return out


def plane_distance(depth_mm: np.ndarray, pixels: np.ndarray, ref: np.ndarray, normal: np.ndarray,
                   intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    u, v = pixels[:, 0], pixels[:, 1]
    z = depth_mm[v, u].astype(np.float64)
    ok = z > 0
    pts = deproject_pixels(intr, u[ok], v[ok], z[ok])
    return (pts - ref) @ normal, z[ok]


# --- noise model ------------------------------------------------------------------------------------------------------


def test_noise_rms_matches_d415_formula_and_grows_with_z_squared() -> None:
    rng = np.random.default_rng(7)
    sigmas = {}
    for z in (1000.0, 2000.0, 3000.0):
        clean = render_depth_mm(wall_scene(z), INTR, LEVEL)
        noisy = apply_d415_noise(clean, INTR, rng)
        roi = (slice(40, 440), slice(120, 800))                 # clear of the left-edge stereo band
        valid = noisy[roi] > 0
        assert valid.mean() > 0.97, "a flat wall should be almost fully valid"
        err = noisy[roi][valid].astype(np.float64) - clean[roi][valid]
        sigmas[z] = float(err.std())
        expected = z * z * 0.08 / (INTR.fx * 55.0)
        assert float(depth_rms_mm(z, INTR.fx)) == pytest.approx(expected, rel=1e-5)
        assert sigmas[z] == pytest.approx(expected, rel=0.30), (z, sigmas[z], expected)
        assert abs(float(err.mean())) < 0.2 * expected + 0.5, "noise must be unbiased"
    assert sigmas[2000.0] / sigmas[1000.0] == pytest.approx(4.0, rel=0.2)
    assert sigmas[3000.0] / sigmas[1000.0] == pytest.approx(9.0, rel=0.2)


def test_noise_is_spatially_correlated() -> None:
    clean = render_depth_mm(wall_scene(2500.0), INTR, LEVEL)
    err = apply_d415_noise(clean, INTR, np.random.default_rng(3)).astype(np.float64) - clean
    a, b = err[100:400, 200:700], err[100:400, 201:701]
    ok = (a > -500) & (b > -500)                                # drop invalid (0 − clean) pixels
    corr = np.corrcoef(a[ok], b[ok])[0, 1]
    assert 0.4 < corr < 0.95, f"neighbouring pixels should share most of their noise, r = {corr:.2f}"


def test_shadow_band_is_left_of_near_object_with_stereo_width() -> None:
    scene = wall_scene(3000.0)
    scene.add_box((-200.0, -200.0, 0.0), (200.0, 200.0, 100.0), origin=(0.0, 0.0, 1000.0))
    clean = render_depth_mm(scene, INTR, LEVEL)
    noisy = apply_d415_noise(clean, INTR, np.random.default_rng(1))
    rows = range(200, 280)
    cols = np.flatnonzero(clean[240] < 2000)
    left, right = int(cols.min()), int(cols.max())
    width = shadow_band_px(INTR.fx, 1000.0, 3000.0)
    assert width == pytest.approx(INTR.fx * 55 * (1 / 1000 - 1 / 3000))
    band = noisy[rows, left - int(width) + 1:left]
    assert (band == 0).mean() > 0.95, "the band left of the near box must be invalid"
    beyond = noisy[rows, left - int(width) - 8:left - int(width) - 2]
    assert (beyond > 0).mean() > 0.9, "the wall further left is valid again"
    after = noisy[rows, right + 1:right + 1 + int(width)]
    assert (after > 0).mean() > 0.9, "no shadow band on the right of the near box"
    runs = [int(np.argmax(noisy[r, :left][::-1] > 0)) for r in rows]
    assert float(np.median(runs)) == pytest.approx(width, abs=2.0)


def test_flying_pixels_dropouts_and_range_limits() -> None:
    scene = wall_scene(3000.0)
    scene.add_box((-200.0, -200.0, 0.0), (200.0, 200.0, 100.0), origin=(0.0, 0.0, 1000.0))
    clean = render_depth_mm(scene, INTR, LEVEL)
    noisy = apply_d415_noise(clean, INTR, np.random.default_rng(2)).astype(np.float64)
    right = int(np.flatnonzero(clean[240] < 2000).max())
    edge = noisy[150:330, right - 1:right + 3]
    assert ((edge > 1100) & (edge < 2900)).any(), "depth edges should show flying (mixed) pixels"
    dropped = (noisy[40:440, 120:800] == 0).mean()
    assert 0.0005 < dropped < 0.05
    far = apply_d415_noise(render_depth_mm(wall_scene(12000.0), INTR, LEVEL), INTR, np.random.default_rng(0))
    assert not far.any(), "nothing beyond the D415's ~10 m range"
    near = apply_d415_noise(render_depth_mm(wall_scene(200.0), INTR, LEVEL), INTR, np.random.default_rng(0))
    assert not near.any(), "nothing inside the minimum range"


# --- ground truth vs render -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("scenario, seed", [("floor", 1), ("rack", 4), ("long", 2), ("loaded", 5)])
def test_noise_free_face_at_reference_row_lies_on_truth_plane(scenario: str, seed: int) -> None:
    player = ScenarioPlayer(scenario, seed, INTR, 30.0)
    shot = player.shot(0)
    depth = render_depth_mm(shot.scene, INTR, shot.mount)
    gt = ground_truth(shot, INTR, scenario, 0.0)
    target = next(p for p in gt["pallets"] if p["target"])
    ref, normal = face_plane(target, shot.mount)
    row = round(project_points(INTR, ref[None])[0][1])
    checked = 0
    for pixels in front_block_pixels(target, shot.mount, INTR, shrink_mm=10.0):
        on_row = pixels[pixels[:, 1] == row]
        if len(on_row) == 0:
            continue
        dist, _ = plane_distance(depth, on_row, ref, normal, INTR)
        assert len(dist) == len(on_row)
        assert np.abs(dist).max() < 1.0, (scenario, np.abs(dist).max())
        checked += len(dist)
    assert checked >= 10, "the reference row should cross the front blocks"


@pytest.mark.parametrize("scenario, seed", [("floor", 0), ("rack", 1), ("pair", 2), ("long", 3), ("still", 0)])
def test_noisy_front_blocks_lie_on_truth_plane(scenario: str, seed: int) -> None:
    frame = SimulatedD415(scenario, seed=seed).frame(0)
    mount = frame.mount
    assert mount is not None and frame.ground_truth is not None
    target = next(p for p in frame.ground_truth["pallets"] if p["target"])
    ref, normal = face_plane(target, mount)
    blocks = front_block_pixels(target, mount, frame.intrinsics)
    assert len(blocks) == 3
    dist, z = plane_distance(frame.depth_mm(), np.concatenate(blocks), ref, normal, frame.intrinsics)
    assert len(dist) > 50
    sigma = depth_rms_mm(z, frame.intrinsics.fx).astype(np.float64) + 0.5     # + quantisation
    assert np.median(np.abs(dist)) < np.median(sigma)
    assert (np.abs(dist) < 3 * sigma).mean() > 0.95


# --- sources and scenarios --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("width, height, frames", [(848, 480, 3), (1280, 720, 2)])
@pytest.mark.parametrize("scenario", [s for s in SCENARIOS if s not in TYPE_SCENARIOS    # test_pallet_catalogue
                                      and s not in PUTAWAY_SCENARIOS])
def test_every_scenario_renders_with_sane_ground_truth(scenario: str, width: int, height: int, frames: int) -> None:
    src = SimulatedD415(scenario, seed=11, width=width, height=height, n_frames=frames)
    intr = d415_intrinsics(width, height)
    seen = []
    with src:
        for frame in src:
            assert frame.depth.dtype == np.uint16 and frame.depth.shape == (height, width)
            assert frame.depth_scale_m == 0.001 and frame.intrinsics == intr
            assert frame.timestamp_ms == pytest.approx(frame.frame_number * 1000.0 / 30.0)
            assert (frame.depth > 0).mean() > 0.3
            gt = frame.ground_truth
            assert set(gt) == GT_KEYS and gt["scenario"] == scenario
            assert gt["mount"] == frame.mount.to_dict()
            assert 250 <= gt["mount"]["height_mm"] <= 900 and -6 <= gt["mount"]["pitch_deg"] <= 0
            assert abs(gt["mount"]["roll_deg"]) <= 1
            targets = [p for p in gt["pallets"] if p["target"]]
            assert len(targets) == (0 if scenario in ("empty", "calibration") else 1)
            shown = MIXED_TYPES if scenario == "mixed" else ("epal", "epal-long")
            for p in gt["pallets"]:
                assert set(p) == PALLET_KEYS and p["type"] in shown
                # turned: a pallet set down past the yaw the search is sized for (scenarios.TURNED_YAW_DEG)
                assert abs(p["yaw_deg"]) <= (45.0 if scenario == "turned" and p["target"] else 18.0)
                if scenario == "turned" and p["target"]:
                    assert abs(p["yaw_deg"]) >= 25.0
            for p in targets:
                assert 1100 < p["z_mm"] < 3400
                u, v = project_points(intr, np.array([[p["x_mm"], p["y_mm"], p["z_mm"]]]))[0]
                assert 0.05 * width < u < 0.95 * width and 0.05 * height < v < 0.95 * height
                assert frame.depth[int(v), int(u)] >= 0
                if scenario == "long":
                    assert p["type"] == "epal-long"
            seen.append(gt)
    assert len(seen) == frames
    assert src.read() is None and src.stop_reason.kind is StopKind.END_OF_STREAM


def test_sequences_move_the_camera_not_the_scene() -> None:
    approach = [f.ground_truth["pallets"][0] for f in SimulatedD415("approach", seed=5, n_frames=61)]
    z = np.array([p["z_mm"] for p in approach])
    assert z[0] == pytest.approx(3200.0, abs=150.0) and z[60] == pytest.approx(1200.0, abs=150.0)
    assert np.allclose(np.diff(z), -1000.0 / 30.0, rtol=0.05)    # 1 m/s; camera z ≈ level z (pitch ≤ 6°)
    assert len({p["yaw_deg"] for p in approach}) == 1
    still = SimulatedD415("still", seed=5, n_frames=3)
    frames = list(still)
    assert frames[0].ground_truth["pallets"] == frames[2].ground_truth["pallets"]
    assert frames[0].ground_truth["pallets"][0]["z_mm"] == pytest.approx(2000.0, abs=120.0)
    assert not np.array_equal(frames[0].depth, frames[1].depth), "sensor noise still differs per frame"


def test_same_seed_same_bytes_other_seed_other_bytes() -> None:
    for scenario in ("rack", "still"):
        a = [f.depth.tobytes() for f in SimulatedD415(scenario, seed=42, n_frames=2)]
        b = [f.depth.tobytes() for f in SimulatedD415(scenario, seed=42, n_frames=2)]
        c = [f.depth.tobytes() for f in SimulatedD415(scenario, seed=43, n_frames=2)]
        assert a == b
        assert a[0] != c[0] and a[1] != c[1]
    gt1 = SimulatedD415("pair", seed=9).frame(4).ground_truth
    gt2 = SimulatedD415("pair", seed=9).frame(4).ground_truth
    assert gt1 == gt2


def test_noise_off_is_the_quantised_render() -> None:
    frame = SimulatedD415("floor", seed=3, noise=False).frame(0)
    shot = ScenarioPlayer("floor", 3, INTR, 30.0).shot(0)
    clean = render_depth_mm(shot.scene, INTR, shot.mount)
    ok = (clean > 300) & (clean < 10000)
    assert np.abs(frame.depth[ok].astype(np.float64) - clean[ok]).max() <= 0.5 + 1e-3
    assert not frame.depth[~ok].any()


def test_pallet_geometry_comes_from_pallet_types() -> None:
    scene = Scene(floor=False)
    pallet = scene.add_pallet(epal(), 0.0, 2000.0, yaw_deg=0.0, target=True)
    assert len(scene.all_boxes()) == len(epal().boxes)
    depth = render_depth_mm(scene, INTR, Mount(height_mm=pallet.underside_mm + 50.0))
    # Camera at the reference height, looking straight at the face: the middle block's front at 2000 mm.
    assert depth[round(INTR.cy), round(INTR.cx)] == pytest.approx(2000.0, abs=1e-2)


def test_realtime_paces_frames_and_unknown_scenario_fails() -> None:
    src = SimulatedD415("still", n_frames=4, fps=50.0, realtime=True)
    start = time.monotonic()
    assert len(list(src)) == 4
    assert time.monotonic() - start >= 3 / 50.0 * 0.9
    with pytest.raises(SourceError, match="unknown scenario"):
        SimulatedD415("nowhere")


def test_sim_cli_writes_a_folder_that_reads_back_identically(tmp_path, capsys) -> None:
    out = tmp_path / "rec"
    rc = cli.main(["sim", "--scenario", "rack", "--frames", "3", "--seed", "6", "--out", str(out)])
    assert rc == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "3 frames" in err[0] and "rack" in err[0]
    expected = list(SimulatedD415("rack", seed=6, n_frames=3, noise="d415-real"))   # the CLI default
    with FolderSource(out) as src:
        got = list(src)
        assert src.fps == 30.0
    assert len(got) == 3
    for e, g in zip(expected, got, strict=True):
        assert np.array_equal(e.depth, g.depth)
        assert g.intrinsics == e.intrinsics
        assert g.timestamp_ms == pytest.approx(e.timestamp_ms)
        assert g.mount == e.mount, "each frame's own mount survives the recording"
        assert {k: v for k, v in g.ground_truth.items() if k != "frame"} == e.ground_truth
    rc = cli.main(["sim", "--scenario", "floor", "--frames", "1", "--out", str(tmp_path / "b"),
                   "--width", "1280", "--height", "720", "--no-noise"])
    assert rc == 0
    with FolderSource(tmp_path / "b") as src:
        assert next(iter(src)).depth.shape == (720, 1280)
    assert cli.main(["sim", "--frames", "1", "--out", str(out)]) == 1, "never mixes into an old recording"
    assert "--force" in capsys.readouterr().err
    assert cli.main(["sim", "--frames", "1", "--out", str(out), "--force"]) == 0
    with FolderSource(out) as src:
        assert len(src) == 1


def test_floor_lies_at_the_mount_height() -> None:
    mount = Mount(height_mm=640.0, pitch_deg=-5.0, roll_deg=0.8)
    depth = render_depth_mm(Scene(), INTR, mount)
    v, u = np.nonzero(depth[300:, :] > 0)
    v = v + 300
    pts = deproject_pixels(INTR, u, v, depth[v, u])
    level_y = pts @ mount.level_from_camera()[1]
    assert np.abs(level_y - 640.0).max() < 0.5
    assert not depth[:150].any(), "nothing above the horizon without walls"
