"""The whole chain on the simulator: estimate → track → flags → snapshot."""

from __future__ import annotations

import pytest

from appliance.config import resolve_pallet_type
from appliance.pallet_types import epal
from appliance.pipeline import Pipeline
from appliance.settings import Settings
from drivers.simulator import SimulatedD415
from tests.conftest import untimed


def _run(scenario: str, n: int, seed: int) -> list:
    p = Pipeline(untimed(Settings()), epal())
    src = SimulatedD415(scenario=scenario, seed=seed, n_frames=n)
    src.open()
    out = [(f, p.process(f)) for f in src]
    src.close()
    return out


def test_still_pallet_gets_a_confirmed_track_with_valid_flags() -> None:
    results = _run("still", 15, seed=11)
    last = results[-1][1]
    flags = last.record()["flags"]
    assert flags["tracked_valid"] and flags["alpha_valid"] and flags["beta_valid"]
    assert flags["sequence"] == 15 and flags["result_age"] == 0
    gt = results[-1][0].ground_truth["pallets"][0]
    assert last.tracked_camera["z_mm"] == pytest.approx(gt["z_mm"], abs=20.0)
    assert last.vehicle["distance_mm"] == pytest.approx(gt["z_mm"], rel=0.2)
    assert last.snapshot.left_pocket_y_mm > last.snapshot.right_pocket_y_mm


def test_empty_scene_never_confirms_a_track() -> None:
    for _, r in _run("empty", 20, seed=12):
        assert not r.snapshot.tracked_valid and r.tracked_camera is None
        assert not r.snapshot.alpha_valid and not r.snapshot.beta_valid
    assert r.snapshot.result_age == 255


def test_approach_tracked_output_is_valid_only_when_within_spec() -> None:
    """3.2 → 1.2 m at 1 m/s (seed 13, not a tuning seed): every frame that reads tracked_valid has its yaw within
    0.6° (2 × the 0.3° 1σ validity limit) and position within 10 mm of the truth, and the track becomes valid
    before 2 m (seed 001's 1 cm / 1° at 2 m needs it there)."""
    import math

    from appliance.metrics import pose_error, target_of
    results = _run("approach", 60, seed=13)
    valid = [(f, r) for f, r in results if r.snapshot.tracked_valid]
    assert valid
    assert target_of(valid[0][0].ground_truth)["z_mm"] > 2000.0
    for f, r in valid:
        pos_mm, yaw_deg = pose_error(r.tracked_camera, target_of(f.ground_truth))
        assert pos_mm <= 10.0 and yaw_deg <= 0.6, (f.frame_number, pos_mm, yaw_deg)
    assert math.isfinite(valid[-1][1].vehicle["alpha_deg"])


def test_tracking_frames_between_full_searches_keep_every_measurement() -> None:
    """On a continuous approach, most frames search no depth slice (the tracked pallets are registered from
    their predicted poses), every 10th all of them; the accepted poses are those of the always-full search
    within a few mm. A jump to another scene (a different pallet elsewhere) is searched in full in the same
    frame: no measurement is lost; when the pallet is gone, no tracked pallet's seed is accepted."""
    import dataclasses

    def run(every: int, frames: list) -> tuple[list, list[int]]:
        st = untimed(Settings())
        p = Pipeline(dataclasses.replace(st, tracking=dataclasses.replace(st.tracking, full_search_every=every)),
                     epal())
        searched: list[int] = []
        orig = p.estimator._pockets

        def count(ctx, sl):
            searched[-1] += 1
            return orig(ctx, sl)
        p.estimator._pockets = count
        out = []
        for f in frames:
            searched.append(0)
            out.append(p.process(f))
        return out, searched

    with SimulatedD415(scenario="approach", seed=151, n_frames=30) as src:
        frames = list(src)
    with SimulatedD415(scenario="floor", seed=22, n_frames=3) as src:
        frames += list(src)                                  # the scene jumps
    with SimulatedD415(scenario="empty", seed=22, n_frames=3) as src:
        frames += list(src)                                  # ... and the pallet is gone
    full, n_full = run(0, frames)
    tracking, n_tracking = run(10, frames)
    assert all(g <= f for g, f in zip(n_tracking[:30], n_full[:30], strict=True))
    assert sum(1 for n in n_tracking[:30] if n == 0) >= 20, n_tracking        # tracking frames
    assert sum(n_tracking[:30]) < 0.35 * sum(n_full[:30]), (n_tracking, n_full)
    assert [r.measurement.accepted for r in tracking] == [r.measurement.accepted for r in full]
    assert all(r.measurement.accepted for r in tracking[30:33])
    assert not any(r.measurement.accepted for r in tracking[33:])     # no seed is accepted where nothing is
    for a, b in zip(full, tracking, strict=True):
        if a.measurement.accepted:
            pa, pb = a.measurement.target.pose, b.measurement.target.pose
            assert abs(pa.x_mm - pb.x_mm) < 5.0 and abs(pa.z_mm - pb.z_mm) < 5.0


def test_a_frame_error_advances_nothing_and_its_line_has_the_keys_of_a_frame_line() -> None:
    """Pipeline.frame_error is what the live loop does with a FrameError (nothing published, nothing
    stepped): the frames after it come out exactly as without it, and its replay line has every key of a
    processed frame's line, flags included, with the counters the PLC still reads."""
    from drivers.base import FrameError
    frames = [f for f, _ in _run("still", 6, seed=11)]
    plain = Pipeline(untimed(Settings()), epal())
    want = [plain.process(f).record() for f in frames]
    p = Pipeline(untimed(Settings()), epal())
    got = [p.process(f).record() for f in frames[:4]]
    err = p.frame_error(FrameError(99, "a corrupt frame")).record()
    got += [p.process(f).record() for f in frames[4:]]
    strip = ("latency_ms",)
    assert [{k: v for k, v in o.items() if k not in strip} for o in got] == \
        [{k: v for k, v in o.items() if k not in strip} for o in want]
    assert set(err) == set(got[3]) and set(err["flags"]) == set(got[3]["flags"])
    assert err["frame"] == 99 and err["reason"] == "frame_error" and err["timestamp_ms"] is None
    assert err["tracked"] is None and not err["found"] and not err["flags"]["tracked_valid"]
    assert (err["flags"]["sequence"], err["flags"]["result_age"]) == (got[3]["flags"]["sequence"],
                                                                       got[3]["flags"]["result_age"])


def test_tracked_valid_needs_a_recent_measurement_of_the_target() -> None:
    """A confirmed track coasting on its prediction (the pallet hidden: no depth where it stood) stays a track
    until [tracking] drop_after_ms, but is valid to steer by only [tracking] valid_max_age_ms after its last
    measurement."""
    import dataclasses

    import numpy as np
    p = Pipeline(untimed(Settings()), epal())
    with SimulatedD415(scenario="still", seed=13, n_frames=15) as src:
        frames = list(src)
    assert p.process(frames[0]).snapshot is not None
    for f in frames[1:12]:
        last = p.process(f)
    assert last.snapshot.tracked_valid
    t0 = frames[11].timestamp_ms
    blank = [dataclasses.replace(f, depth=np.zeros_like(f.depth)) for f in frames[12:15]]
    valid = [p.process(f).snapshot.tracked_valid for f in blank]       # 33, 67, 100 ms after the last measurement
    assert valid == [True, True, True]
    later = dataclasses.replace(blank[-1], timestamp_ms=t0 + 150.0, frame_number=99)
    res = p.process(later)
    assert not res.snapshot.tracked_valid and p.tracker.target() is not None     # still tracked, not valid


def test_a_rack_approach_never_reports_the_neighbour_seen_before_the_pallet_in_front() -> None:
    """Issue 16: on the realistic D4xx model the first frames of this rack approach (tuning seed 101) accept the
    left neighbour while the pallet in front shows only as a face without found pockets. Before the tracker took
    its target from the estimator's choice, 7 of the first 10 frames reported the neighbour (the tracker had
    confirmed it from the accepted candidates of ``target_unclear`` frames and made it the focus); now no frame
    reports it, measured or tracked. With the small holes filled for the search ([estimator] fill_holes, the
    default) the pallet in front is found in most of them; without, the frames say the target is unclear."""
    import dataclasses

    from appliance.metrics import FALSE_ACCEPT_DEG, FALSE_ACCEPT_MM, pose_error, target_of

    base = untimed(Settings())
    for fill in (False, True):
        s = dataclasses.replace(base, estimator=dataclasses.replace(base.estimator, fill_holes=fill))
        pipe = Pipeline(s, resolve_pallet_type(s.pallet), mount_from_frames=True)
        unclear = accepted = 0
        with SimulatedD415("rack-approach", seed=101, n_frames=14, noise="d415-real") as src:
            for f in src:
                r = pipe.process(f).record()
                truth = target_of(f.ground_truth)
                unclear += r["reason"] == "target_unclear"
                accepted += bool(r["accepted"])
                for pose in (r["pallet"] if r["accepted"] else None, r["tracked"]):
                    if pose is not None:
                        e, dy = pose_error(pose, truth)
                        assert e <= FALSE_ACCEPT_MM and dy <= FALSE_ACCEPT_DEG, (fill, f.frame_number, r["reason"])
        if fill:
            assert accepted >= 10, accepted      # the pallet in front found, its speckled pockets filled
        else:
            assert unclear >= 7      # the neighbour was there to be reported: the frames say the target is unclear
