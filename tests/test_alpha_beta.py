"""α, β and distance from the tracked pose equal the analytic values of the simulator's truth
(noise-free frames), with the signs of seed 003's figures (tests/test_vehicle.py checks the signs)."""

from __future__ import annotations

import pytest

from appliance.geometry import CameraPose, camera_to_level_pose
from appliance.pallet_types import epal
from appliance.pipeline import Pipeline
from appliance.settings import Settings
from appliance.vehicle import misalignment
from drivers.simulator import SimulatedD415
from tests.conftest import untimed


@pytest.mark.parametrize("seed", [2, 3, 4, 5])
def test_noise_free_alpha_beta_distance_match_the_truth(seed: int) -> None:
    pipeline = Pipeline(untimed(Settings()), epal())
    src = SimulatedD415(scenario="still", seed=seed, n_frames=10, noise=False)
    src.open()
    checked = 0
    for frame in src:
        r = pipeline.process(frame)
        if r.vehicle is None:
            continue
        g = frame.ground_truth["pallets"][0]
        truth = pipeline.vehicle_frame(frame.mount).pose_from_level(
            camera_to_level_pose(CameraPose(g["x_mm"], g["y_mm"], g["z_mm"], g["yaw_deg"]), frame.mount))
        m = misalignment(truth)
        assert r.vehicle["alpha_deg"] == pytest.approx(m.alpha_deg, abs=0.1)
        assert r.vehicle["beta_deg"] == pytest.approx(m.beta_deg, abs=0.1)
        assert r.vehicle["distance_mm"] == pytest.approx(m.distance_mm, abs=1.0)
        checked += 1
    src.close()
    assert checked >= 5
