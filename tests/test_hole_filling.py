"""The estimator's small-hole filling ([estimator] fill_holes, appliance/estimator/hole_filling.py): holes that
hold no HOLE_PX square take the farthest depth around them, on a copy the estimator alone sees."""

from __future__ import annotations

import dataclasses

import numpy as np

from appliance.estimator import Estimator
from appliance.estimator.hole_filling import HOLE_PX, fill_small_holes, kernel_px
from appliance.geometry import Mount, d415_intrinsics
from appliance.settings import EstimatorSettings
from drivers.base import Frame

INTR = d415_intrinsics(848, 480)


def _frame(depth: np.ndarray) -> Frame:
    return Frame(frame_number=3, timestamp_ms=100.0, depth=depth, depth_scale_m=0.001, intrinsics=INTR,
                 mount=Mount())


def test_small_holes_take_the_depth_around_them_and_large_ones_stay_unseen() -> None:
    depth = np.full((480, 848), 2000, np.uint16)
    depth[:, 600:] = 3500                                  # a farther surface on the right
    depth[100:104, 100:105] = 0                            # speckle on the near face (20 px)
    depth[200:210, 300:310] = 0                            # a larger blob, still small (10 px across)
    depth[300:340, 100:160] = 0                            # a region the camera does not see (40 × 60 px)
    depth[50:55, 598:603] = 0                              # speckle across the depth jump
    depth[400:480, 700:704] = 0                            # a band 4 px wide (a stereo camera's at a jump)
    assert 10 < HOLE_PX == kernel_px(848) < 40 and kernel_px(424) == 9 and kernel_px(176) == 3
    raw = depth.copy()
    filled = fill_small_holes(_frame(depth)).depth
    assert np.array_equal(depth, raw)                      # the camera's frame is not touched
    assert (filled[100:104, 100:105] == 2000).all() and (filled[200:210, 300:310] == 2000).all()
    assert (filled[300:340, 100:160] == 0).all()           # left unseen: no surface is made up there
    assert set(np.unique(filled[50:55, 598:603])) <= {2000, 3500}
    assert (filled[400:480, 700:704] == 3500).all()
    assert np.array_equal(filled[raw > 0], raw[raw > 0])   # valid depth is kept as it was


def test_a_frame_the_estimator_refuses_passes_unchanged() -> None:
    bad = _frame(np.zeros((240, 424), np.uint16))
    assert fill_small_holes(bad) is bad
    wrong = dataclasses.replace(bad, depth=np.zeros((480, 848), np.float32))
    assert fill_small_holes(wrong) is wrong


def test_the_estimator_fills_its_own_copy_and_can_be_told_not_to() -> None:
    depth = np.full((480, 848), 2500, np.uint16)
    depth[::7, ::5] = 0
    f = _frame(depth)
    before = depth.copy()
    m = Estimator(EstimatorSettings(frame_budget_ms=0.0)).estimate(f, f.mount)
    assert np.array_equal(f.depth, before) and "Hole filling" in m.timings_ms
    off = Estimator(EstimatorSettings(frame_budget_ms=0.0, fill_holes=False)).estimate(f, f.mount)
    assert "Hole filling" not in off.timings_ms


def test_a_coarse_sensor_is_left_as_it_is() -> None:
    """176 px wide (the real ToF recording's sensor): the scaled square is 3 px, under MIN_KERNEL_PX: a single-pixel
    hole there is 16 mm of face edge, and the farthest neighbour would move the edge by it."""
    from appliance.estimator.hole_filling import MIN_KERNEL_PX
    from appliance.geometry import Intrinsics
    intr = Intrinsics(176, 132, 150.0, 150.0, 88.0, 66.0)
    depth = np.full((132, 176), 2600, np.uint16)
    depth[60, 80] = 0
    f = dataclasses.replace(_frame(np.full((480, 848), 1, np.uint16)), depth=depth, intrinsics=intr)
    assert kernel_px(176) < MIN_KERNEL_PX <= kernel_px(424)
    assert fill_small_holes(f) is f
