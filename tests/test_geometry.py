"""Frames and conventions of docs/frames.md, checked numerically."""

from __future__ import annotations

import numpy as np
import pytest

from appliance.geometry import (
    CameraPose,
    Intrinsics,
    Mount,
    PalletPose,
    camera_to_level_pose,
    d415_intrinsics,
    deproject_pixels,
    level_to_camera_pose,
    project_points,
)


def test_deproject_then_project_is_identity() -> None:
    intr = d415_intrinsics(848, 480)
    rng = np.random.default_rng(1)
    u, v = rng.uniform(0, 848, 100), rng.uniform(0, 480, 100)
    z = rng.uniform(300, 5000, 100)
    pts = deproject_pixels(intr, u, v, z)
    assert np.allclose(pts[:, 2], z)
    assert np.allclose(project_points(intr, pts), np.stack([u, v], -1))


def test_d415_modes_share_the_lens() -> None:
    a, b = d415_intrinsics(1280, 720), d415_intrinsics(848, 480)
    assert b.fx == pytest.approx(a.fx * 848 / 1280)
    hfov = 2 * np.degrees(np.arctan(a.width / 2 / a.fx))
    assert 60 < hfov < 70  # the D415's ~65° horizontal field of view


def test_positive_yaw_brings_the_right_side_nearer() -> None:
    pose = PalletPose(0.0, 0.0, 2000.0, 10.0)
    right_end = pose.matrix() @ np.array([400.0, 0, 0, 1])
    left_end = pose.matrix() @ np.array([-400.0, 0, 0, 1])
    assert right_end[2] < 2000.0 < left_end[2]


def test_from_matrix_recovers_a_4dof_pose() -> None:
    pose = PalletPose(-120.5, 310.0, 2450.0, -12.25)
    back = PalletPose.from_matrix(pose.matrix())
    assert back == pytest.approx(pose)


def test_negative_pitch_looks_down() -> None:
    level_from_cam = Mount(600.0, -10.0, 0.0).level_from_camera()
    optical_axis_in_level = level_from_cam @ np.array([0.0, 0.0, 1.0])
    assert optical_axis_in_level[1] > 0  # level y points down: the camera looks below the horizon


def test_positive_roll_turns_image_x_towards_image_y() -> None:
    level_from_cam = Mount(600.0, 0.0, 5.0).level_from_camera()
    # a point on the level horizontal to the right appears below the image centre line
    cam = level_from_cam.T @ np.array([1.0, 0.0, 0.0])
    assert cam[1] < 0 and level_from_cam @ np.array([1.0, 0, 0]) @ np.array([0, 1.0, 0]) > 0


def test_camera_level_pose_round_trip() -> None:
    mount = Mount(700.0, -4.0, 0.7)
    pose = PalletPose(100.0, 450.0, 2200.0, 7.0)
    cam = level_to_camera_pose(pose, mount)
    assert isinstance(cam, CameraPose)
    back = camera_to_level_pose(cam, mount)
    assert (back.x_mm, back.y_mm, back.z_mm, back.yaw_deg) == pytest.approx(
        (pose.x_mm, pose.y_mm, pose.z_mm, pose.yaw_deg))


def test_bad_intrinsics_are_refused() -> None:
    with pytest.raises(ValueError, match="focal"):
        Intrinsics(10, 10, 0.0, 1.0, 5, 5)
    with pytest.raises(ValueError, match="size"):
        Intrinsics(0, 10, 1.0, 1.0, 5, 5)
