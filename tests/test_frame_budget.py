"""The frame time budget (``[estimator] frame_budget_ms``, :mod:`appliance.estimator.deadline`).

No test here measures time: every deadline runs on an injected clock, so what is tested is the logic (where the
search stops, that the target is still registered and judged, what the measurement says), on any machine load.
"""

from __future__ import annotations

import dataclasses

import pytest

from appliance.config import ConfigError, parse_config
from appliance.estimator import Estimator, front_view, rectangles, slicing
from appliance.estimator.deadline import Deadline
from appliance.estimator.model import PalletModel
from appliance.geometry import PalletPose
from appliance.pallet_types import epal
from appliance.settings import EstimatorSettings
from drivers.simulator import SimulatedD415
from tests.test_estimator_steps import view_of, yawed_face


class Clock:
    """A fake clock (seconds): ``now`` where the test sets it, or advancing ``tick`` per read; counts reads."""

    def __init__(self, now: float = 0.0, tick: float = 0.0) -> None:
        self.now, self.tick, self.reads = now, tick, 0

    def __call__(self) -> float:
        self.reads += 1
        t = self.now
        self.now += self.tick
        return t


class ExpiresAfter:
    """A clock that reads 0 for its first ``n`` reads after the deadline's start, then far past any budget."""

    def __init__(self, n: int) -> None:
        self.left = n + 1        # the deadline's own start read

    def __call__(self) -> float:
        self.left -= 1
        return 0.0 if self.left >= 0 else 1e6


def test_deadline_expires_with_its_reserve_and_records_each_cut_once() -> None:
    clock = Clock(10.0)
    d = Deadline(33.0, clock)
    assert not d.expired()
    clock.now = 10.0 + 0.024
    assert not d.expired() and d.expired(reserve_ms=10.0)
    clock.now = 10.0 + 0.033
    assert d.expired() and d.spent_ms() == pytest.approx(33.0)
    d.cut_short("front view")
    d.cut_short("front view")
    assert d.cut == ["front view"]


@pytest.mark.parametrize("budget", [0.0, -1.0])
def test_no_budget_never_expires_and_reads_no_clock(budget: float) -> None:
    clock = Clock(tick=1e6)
    d = Deadline(budget, clock)
    assert d.unlimited and not any(d.expired(5.0) for _ in range(10)) and clock.reads == 1


def _yawed_slices():
    s, model = EstimatorSettings(), PalletModel.build(epal())
    view = view_of(yawed_face(PalletPose(120.0, 250.0, 2300.0, 14.0)))
    for z0 in (2000.0, 2100.0, 2200.0):
        mask = slicing.slice_mask(view.z, z0, s.slice_depth_mm)
        yield view, mask, z0, model, s, front_view.face_boxes(rectangles.contours(mask), view, z0, model, s)


def test_find_pallets_within_the_budget_finds_what_it_finds_without_one() -> None:
    free, timed, seen_free, seen_timed = [], [], [], []
    deadline = Deadline(33.0, Clock())                       # a clock that never moves: never expires
    for view, mask, z0, model, s, boxes in _yawed_slices():
        free += front_view.find_pallets(view, mask, z0, model, s, boxes, seen_free)
        timed += front_view.find_pallets(view, mask, z0, model, s, boxes, seen_timed, deadline)
    assert free and repr(timed) == repr(free) and seen_timed == seen_free and not deadline.cut


def test_find_pallets_stops_when_the_budget_is_spent_and_says_so() -> None:
    deadline = Deadline(33.0, Clock(0.0, tick=0.030))          # 30 ms a read: past 33 - RESERVE_MS at once
    found = []
    for view, mask, z0, model, s, boxes in _yawed_slices():
        assert boxes
        found += front_view.find_pallets(view, mask, z0, model, s, boxes, [], deadline)
    assert found == [] and deadline.cut == [front_view.STEP]


@pytest.fixture(scope="module")
def empty_frame():
    with SimulatedD415("empty", seed=77, n_frames=1) as src:
        return next(iter(src))


@pytest.fixture(scope="module")
def tilted_frame():
    """A frame whose pallet only the front view finds (no slice holds rectangular pockets), in its first slice."""
    with SimulatedD415("tilted", seed=500, n_frames=2) as src:
        return list(src)[1]


def _result(m) -> dict:
    d = m.to_dict()
    d.pop("latency_ms")
    return d


def test_an_empty_frame_over_budget_skips_the_front_view_and_says_budget_exhausted(empty_frame) -> None:
    full = Estimator(EstimatorSettings(frame_budget_ms=0.0)).estimate(empty_frame, empty_frame.mount)
    assert full.reason == "no_pockets" and full.timings_ms.get("Front view match", 0.0) > 0.0
    assert not full.budget_exhausted and full.to_dict()["budget_exhausted"] is False
    est = Estimator()
    est.clock = ExpiresAfter(0)                              # spent before the front view begins
    cut = est.estimate(empty_frame, empty_frame.mount)
    assert cut.reason == "no_pockets" and cut.cut_short == (front_view.STEP,)
    assert cut.to_dict()["budget_exhausted"] is True


def test_a_frame_within_the_budget_is_the_frame_without_one(tilted_frame) -> None:
    f = tilted_frame
    free = Estimator(EstimatorSettings(frame_budget_ms=0.0)).estimate(f, f.mount)
    assert free.accepted and free.timings_ms.get("Front view match", 0.0) > 0.0
    est = Estimator()
    est.clock = Clock()                                      # never moves: always within the budget
    assert _result(est.estimate(f, f.mount)) == _result(free)


def test_a_face_found_before_the_cut_is_still_registered_and_judged(tilted_frame) -> None:
    f = tilted_frame
    free = Estimator(EstimatorSettings(frame_budget_ms=0.0)).estimate(f, f.mount)
    est = Estimator()
    est.clock = ExpiresAfter(3)          # the first slice, its solid and its plane; expired from the next check
    m = est.estimate(f, f.mount)
    assert m.budget_exhausted and m.cut_short == (front_view.STEP,)
    assert m.accepted and m.target is not None and m.target.judged
    # the same face, registered and finished in full (from the first slice's find: the free run may keep a later
    # slice's of the same face, a rough pose that registers to within microns of it)
    p, q = m.pallet, free.pallet
    assert abs(p.x_mm - q.x_mm) < 0.5 and abs(p.y_mm - q.y_mm) < 0.5 and abs(p.z_mm - q.z_mm) < 0.5
    assert abs(p.yaw_deg - q.yaw_deg) < 0.05


def test_frame_budget_is_a_checked_setting() -> None:
    assert EstimatorSettings().frame_budget_ms == 33.0
    s = parse_config("[estimator]\nframe_budget_ms = 20\n", "b.toml")
    assert s.estimator.frame_budget_ms == 20.0 and dataclasses.replace(s.estimator, frame_budget_ms=0.0)
    for bad in ("-1", "5000", '"fast"'):
        with pytest.raises(ConfigError, match="frame_budget_ms"):
            parse_config(f"[estimator]\nframe_budget_ms = {bad}\n", "b.toml")


def test_neighbours_past_the_budget_are_left_unregistered_and_the_target_is_finished() -> None:
    """A frame with several pallets spends most of its time registering the neighbours of its target: past the
    budget (less than NEIGHBOUR_RESERVE_MS left) the remaining ones are reported at their rough poses, unjudged by
    ICP (``not_registered``), and the likely target is registered, finished and judged as without a budget."""
    from appliance.estimator.estimator import NEIGHBOUR_STEP, NOT_REGISTERED

    with SimulatedD415("close", seed=501, n_frames=3) as src:
        frames = list(src)
    checked = 0
    for f in frames:
        free = Estimator(EstimatorSettings(frame_budget_ms=0.0)).estimate(f, f.mount)
        if not free.accepted or len(free.candidates) < 2 or free.timings_ms.get("Front view match", 0.0) > 0.0:
            continue
        est = Estimator()
        est.clock = ExpiresAfter(0)                          # spent once the slices are searched
        m = est.estimate(f, f.mount)
        assert m.accepted and m.cut_short == (NEIGHBOUR_STEP,) and m.budget_exhausted
        assert repr(m.target.pose) == repr(free.target.pose) and m.quality == free.quality
        others = [c for c in m.candidates if c is not m.target]
        assert others and all(c.reason == NOT_REGISTERED and c.pose == c.rough for c in others)
        checked += 1
    assert checked >= 2


def test_a_target_found_before_the_cut_is_challenged_by_the_types_the_cut_left_unsearched() -> None:
    """Several types: the front view stops at the budget with some types not searched through, so a target found
    before the cut has not met them. Mixed 4242 frame 53 holds one CP3: cut right after the first face the front
    view finds (a CP1's template fitted 485 mm aside on the CP3's face, which passes the gate), the target used
    to be that CP1; matched on its own plane the CP3 fits better, its face in the CP1's: ``target_unclear``.
    Without a budget the CP3 is the target."""
    from appliance.pallet_types import builtin
    from appliance.settings import MIXED_TYPES

    with SimulatedD415("mixed", seed=4242, n_frames=54, noise="d415-real") as src:
        f = list(src)[53]
    pallets = [builtin(n) for n in MIXED_TYPES]
    free = Estimator(EstimatorSettings(frame_budget_ms=0.0), pallets=pallets).estimate(f, f.mount)
    assert free.accepted and free.target.pallet_type == "cp3" and not free.budget_exhausted
    est = Estimator(pallets=pallets)
    clock = Clock()
    est.clock = clock
    find = front_view.find_pallets

    def spent_after_a_find(*args, **kwargs):
        found = find(*args, **kwargs)
        if found:
            clock.now = 1e6                  # past any budget from the next check on
        return found
    front_view.find_pallets = spent_after_a_find
    try:
        m = est.estimate(f, f.mount)
    finally:
        front_view.find_pallets = find
    assert m.cut_short[0] == front_view.STEP
    ghost = [c for c in m.candidates if c.pallet_type == "cp1" and c.accepted]
    assert ghost and abs(ghost[0].pose.x_mm - free.target.pose.x_mm) > 400.0   # the CP1 found, 485 mm aside
    assert (m.found, m.accepted, m.reason) == (True, False, "target_unclear")
