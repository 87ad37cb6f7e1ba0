"""Issue 19's built-in catalogue in the simulator: every type's scenario renders that type alone in view, and the
estimator configured with the type finds it (a few frames each; ``make accuracy``'s catalogue group measures it)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from appliance.estimator import Estimator
from appliance.estimator.model import PalletModel
from appliance.geometry import project_points
from appliance.pallet_types import BUILTIN, builtin
from appliance.settings import TYPE_SCENARIOS
from drivers.simulator import SimulatedD415
from drivers.simulator.scenarios import TYPE_OF_SCENARIO
from tests.conftest import untimed_estimator

#: a seed no tuning used (tuning uses 100-199, the accuracy table 4242 and 777)
SEED = 913


def test_every_builtin_type_has_its_scenario() -> None:
    assert set(TYPE_OF_SCENARIO.values()) == set(BUILTIN)
    assert set(TYPE_SCENARIOS) == set(TYPE_OF_SCENARIO)


@pytest.mark.parametrize("scenario", TYPE_SCENARIOS)
def test_a_type_scenario_shows_that_type_alone_and_in_view(scenario: str) -> None:
    src = SimulatedD415(scenario, seed=SEED, n_frames=2, noise=False)
    with src:
        for frame in src:
            pallets = frame.ground_truth["pallets"]
            assert len(pallets) == 1 and pallets[0]["target"]
            t = pallets[0]
            assert t["type"] == TYPE_OF_SCENARIO[scenario]
            assert 1100 < t["z_mm"] < 3400 and abs(t["yaw_deg"]) <= 15.5
            u, v = project_points(frame.intrinsics, np.array([[t["x_mm"], t["y_mm"], t["z_mm"]]]))[0]
            assert 0 < u < frame.intrinsics.width and 0 < v < frame.intrinsics.height
            # the reference point (the face's middle, at mid-pocket height) is on the middle block or stringer
            d = float(frame.depth[int(np.rint(v)), int(np.rint(u))])
            assert d == pytest.approx(t["z_mm"], abs=10.0)


@pytest.mark.parametrize("name", list(BUILTIN))
def test_every_type_is_found_where_it_stands(name: str) -> None:
    """Two noisy frames of the type alone: both accepted, each within the false-accept bounds (50 mm, 3°) of the
    truth. Loose on purpose: the chain works for every type; the accuracy table holds the targets."""
    est = Estimator(untimed_estimator(), pallet=builtin(name))
    with SimulatedD415(f"type-{name}", seed=SEED, n_frames=2, noise="d415") as src:
        for frame in src:
            m = est.estimate(frame, frame.mount)
            assert m.accepted, (name, frame.frame_number, m.reason)
            t, p = frame.ground_truth["pallets"][0], m.pallet
            assert math.dist((p.x_mm, p.y_mm, p.z_mm), (t["x_mm"], t["y_mm"], t["z_mm"])) < 50.0
            assert abs(p.yaw_deg - t["yaw_deg"]) < 3.0


def test_only_a_face_a_wall_would_match_checks_every_candidates_pockets() -> None:
    """The GMA's notched side is the one face whose front-view template a solid wall matches (its notches are a
    small part of it); every other built-in keeps the pocket check for tracked poses only (their outputs as
    before)."""
    blind = {name for name in BUILTIN if PalletModel.build(builtin(name)).pockets_must_show}
    assert blind == {"gma", "gma-notched"}
