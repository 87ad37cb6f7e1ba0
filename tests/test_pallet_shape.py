"""Two types whose faces fit alike told apart by their length behind the face (appliance/estimator/pallet_shape)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from appliance.estimator import Estimator, pallet_shape
from appliance.geometry import PalletPose
from appliance.pallet_types import builtin, epal
from drivers import simulator
from tests.conftest import untimed_estimator


def test_predicted_depth_meets_the_nearest_box_then_the_floor():
    """A ray through the face's middle block meets it at the face's distance; one through a pocket meets the
    block behind it or the floor; one above the pallet meets nothing."""
    pallet = epal()
    pose = PalletPose(0.0, 0.0, 2000.0, 0.0)                     # level frame: 2 m ahead, reference point at y 0
    block_y = pallet.y_of_height(pallet.pocket_bottom_mm + pallet.pocket_height_mm / 2.0)
    rays = np.array([[0.0, block_y / 2000.0, 1.0],               # the middle block's front face
                     [0.0, -1.0, 1.0]])                           # up and away
    z = pallet_shape.predicted_depth(rays, pose, pallet.boxes, floor_y_mm=None)
    assert z[0] == pytest.approx(2000.0, abs=1e-6) and math.isinf(z[1])
    floor = pallet_shape.predicted_depth(np.array([[2.0, 0.5, 1.0]]), pose, pallet.boxes, floor_y_mm=1000.0)
    assert floor[0] == pytest.approx(2000.0)                      # beside the pallet: the floor, 1 m down


@pytest.mark.parametrize("truth", ["eur3-long", "epal-long"])
def test_twin_faces_are_told_apart_by_their_length(truth, monkeypatch):
    """An EUR 3 and an EPAL seen from their 1200 mm sides have one face (the same blocks, pockets and boards):
    their templates fit within types.TYPE_MARGIN, and the type was a coin's throw (``type_unclear``). Their
    lengths differ (1000 / 800 mm), which the camera sees along a side or over the deck: seed 777, both types
    configured, frames 0-3: no frame names the other type without flagging it (``type_unclear``), and at least
    three are told by their shape (``type_by_shape``: the true type, not unclear). With the shape's votes never
    enough they are unclear again."""
    src = simulator.SimulatedD415(f"type-{truth}", seed=777, noise="d415-real")
    pallets = [builtin("eur3-long"), builtin("epal-long")]
    frames = [src.frame(i) for i in range(4)]
    shaped = 0
    for f in frames:
        m = Estimator(untimed_estimator(), pallets=pallets).estimate(f, f.mount)
        assert m.accepted and (m.pallet_type == truth or m.type_unclear)
        assert not m.type_by_shape or (m.pallet_type == truth and not m.type_unclear)
        assert m.to_dict()["type_by_shape"] is m.type_by_shape            # in the replay JSON
        shaped += m.type_by_shape
    assert shaped >= 3
    monkeypatch.setattr(pallet_shape, "MIN_VOTES", 10**9)
    unclear = [Estimator(untimed_estimator(), pallets=pallets).estimate(f, f.mount).type_unclear for f in frames]
    assert sum(unclear) >= 3


def test_types_of_one_length_are_not_told_apart_by_shape():
    """EUR 3 and CP1 share the 1000 × 1200 mm footprint (6 mm apart in height): no vote is taken; a pallet's
    boxes stretched to another length keep their cross-section and stand at the same fractions of it."""
    view = None  # decide returns before it looks at the view
    pose = PalletPose(0.0, 0.0, 2000.0, 0.0)
    lengths = (builtin("eur3").length_mm, builtin("cp1").length_mm)
    assert pallet_shape.decide(view, pose, builtin("eur3"), lengths) is None
    long_ = pallet_shape.stretched(epal(), 1500.0)
    assert max(b.hi[2] for b in long_) == pytest.approx(1500.0)
    assert [(b.lo[:2], b.hi[:2]) for b in long_] == [(b.lo[:2], b.hi[:2]) for b in epal().boxes]
