"""Vehicle frame and α/β/distance with the signs of seed 003's figures 28, 32–35."""

from __future__ import annotations

import math

import numpy as np
import pytest

from appliance.geometry import PalletPose
from appliance.settings import MountSettings
from appliance.vehicle import VehicleFrame, VehiclePose, misalignment


def test_level_axes_map_to_forward_left_up() -> None:
    vf = VehicleFrame(MountSettings(height_mm=500.0, x_mm=300.0, y_mm=0.0))
    assert vf.point_from_level(np.array([0.0, 0.0, 1000.0])) == pytest.approx([1300.0, 0.0, 500.0])  # ahead
    assert vf.point_from_level(np.array([100.0, 0.0, 0.0])) == pytest.approx([300.0, -100.0, 500.0])  # right
    assert vf.point_from_level(np.array([0.0, 200.0, 0.0])) == pytest.approx([300.0, 0.0, 300.0])     # down


def test_pose_round_trip_and_yaw_sign() -> None:
    vf = VehicleFrame(MountSettings(height_mm=650.0, x_mm=250.0, y_mm=40.0, yaw_deg=2.0))
    pose = PalletPose(120.0, 480.0, 2300.0, 8.0)
    v = vf.pose_from_level(pose)
    back = vf.pose_to_level(v)
    assert (back.x_mm, back.y_mm, back.z_mm, back.yaw_deg) == pytest.approx((120.0, 480.0, 2300.0, 8.0))
    # level yaw > 0: right side nearer = the face turned clockwise seen from above = negative REP-103 yaw
    assert VehicleFrame(MountSettings()).pose_from_level(PalletPose(0, 0, 2000, 8.0)).yaw_deg == pytest.approx(-8.0)


def test_centred_and_square() -> None:
    m = misalignment(VehiclePose(2000.0, 0.0, 0.0, 0.0))
    assert (m.alpha_deg, m.beta_deg, m.distance_mm) == pytest.approx((0.0, 90.0, 2000.0))


def test_pallet_right_of_the_forks_gives_negative_alpha_and_obtuse_beta() -> None:
    # seed 003 §7.2.2 / fig. 66: "with the pallet to the right of the forks, α is negative while β is obtuse"
    m = misalignment(VehiclePose(1500.0, -300.0, 0.0, 0.0))
    assert m.alpha_deg == pytest.approx(-math.degrees(math.atan2(300, 1500)))
    assert m.beta_deg > 90.0
    assert m.distance_mm == pytest.approx(math.hypot(1500, 300))


def test_pallet_left_gives_positive_alpha_and_acute_beta() -> None:
    m = misalignment(VehiclePose(1500.0, 300.0, 0.0, 0.0))
    assert m.alpha_deg > 0 and m.beta_deg < 90.0


def test_beta_against_the_law_of_cosines_of_fig_35() -> None:
    pose = VehiclePose(1800.0, 250.0, 0.0, 6.0)
    psi = math.radians(6.0)
    p1 = np.array([0.0, 0.0])
    p2 = np.array([1800.0, 250.0])
    p3 = p2 + 400.0 * np.array([math.sin(psi), -math.cos(psi)])  # right end of an 800 mm face
    a, b, c = np.linalg.norm(p1 - p2), np.linalg.norm(p1 - p3), np.linalg.norm(p2 - p3)
    beta = math.degrees(math.acos((a * a + c * c - b * b) / (2 * a * c)))
    assert misalignment(pose).beta_deg == pytest.approx(beta, abs=1e-9)
