"""The Kalman tracker on measurement streams with known truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from appliance.settings import TargetSettings, TrackingSettings
from appliance.tracking import Observation, Odometry, Tracker, measurement_noise, select_target
from appliance.vehicle import VehiclePose

DT_MS = 1000.0 / 30.0


def _noisy(rng: np.random.Generator, x: float, y: float, z: float, yaw: float, scale: float = 1.0) -> Observation:
    """A measurement with the noise the tracker's own model expects at that distance (times ``scale``)."""
    truth = Observation(VehiclePose(x, y, z, yaw), 1.0)
    sig = np.sqrt(np.diag(measurement_noise(truth))) * scale
    n = rng.normal(0.0, 1.0, 4) * sig
    return Observation(VehiclePose(x + n[0], y + n[1], z + n[2], yaw + n[3]), 1.0)


def test_still_pallet_is_smoothed_well_below_the_raw_noise() -> None:
    rng = np.random.default_rng(3)
    tr = Tracker(TrackingSettings(), TargetSettings())
    raw, tracked = [], []
    for k in range(300):
        m = _noisy(rng, 2000.0, 50.0, 61.0, 2.0)
        st = tr.step(k * DT_MS, [m])
        raw.append(m.vector())
        if k >= 30:
            tracked.append(st.target.kf.x[:4].copy())
    raw_sd, tr_sd = np.std(raw[30:], axis=0), np.std(tracked, axis=0)
    assert tr_sd[2] < 0.4 * raw_sd[2]           # height: the floor is flat
    assert tr_sd[1] < 0.85 * raw_sd[1]          # lateral: the vehicle may turn (300 mm/s² allowed)
    assert np.mean(tracked, axis=0)[:3] == pytest.approx([2000.0, 50.0, 61.0], abs=1.0)


def test_approach_at_one_metre_per_second_without_odometry() -> None:
    rng = np.random.default_rng(4)
    tr = Tracker(TrackingSettings(), TargetSettings())
    errs = []
    for k in range(60):
        x_true = 3200.0 - 1000.0 * k / 30.0
        st = tr.step(k * DT_MS, [_noisy(rng, x_true, -20.0, 61.0, -3.0)])
        if k >= 15:
            errs.append(abs(st.target.pose().x_mm - x_true))
    assert np.percentile(errs, 95) < 5.0


def test_odometry_predicts_a_turning_vehicle() -> None:
    tr = Tracker(TrackingSettings(drop_after_ms=5000.0), TargetSettings())
    truth = np.array([2500.0, 0.0])
    odo = Odometry(speed_mm_s=500.0, yaw_rate_deg_s=10.0)
    for k in range(10):
        tr.step(k * DT_MS, [Observation(VehiclePose(*truth, 0.0, 0.0))])
    # move the vehicle for 1 s with no measurement: the pallet must be predicted from odometry alone
    pose_world = truth.copy()
    heading, pos = 0.0, np.zeros(2)
    for k in range(10, 40):
        pos += odo.speed_mm_s * DT_MS / 1000 * np.array([math.cos(heading), math.sin(heading)])
        heading += math.radians(odo.yaw_rate_deg_s) * DT_MS / 1000
        st = tr.step(k * DT_MS, [], odo)
    rel = pose_world - pos
    c, s = math.cos(-heading), math.sin(-heading)
    expected = np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1]])
    got = st.target.pose()
    assert math.hypot(got.x_mm - expected[0], got.y_mm - expected[1]) < 15.0
    assert got.yaw_deg == pytest.approx(-math.degrees(heading), abs=0.5)


@pytest.mark.parametrize("odo", [None, Odometry(speed_mm_s=800.0, yaw_rate_deg_s=-6.0)])
def test_predicted_pose_is_where_the_next_step_moves_the_track_and_moves_nothing(odo) -> None:
    """The seed of a tracking frame is the filter's own prediction, and asking for it changes no track."""
    tr = Tracker(TrackingSettings(), TargetSettings())
    for k in range(8):                                    # an approach at 1 m/s: the filter learns the rate
        tr.step(k * DT_MS, [Observation(VehiclePose(3000.0 - 1000.0 * k / 30.0, 40.0, 61.0, 2.0))])
    before = tr.tracks[0].kf.x.copy()
    (track, predicted), = tr.predicted(10 * DT_MS, odo)
    assert np.array_equal(track.kf.x, before)
    tr.step(10 * DT_MS, [], odo)
    moved = track.pose()
    assert (predicted.x_mm, predicted.y_mm, predicted.z_mm, predicted.yaw_deg) == pytest.approx(
        (moved.x_mm, moved.y_mm, moved.z_mm, moved.yaw_deg), abs=1e-9)
    assert predicted.x_mm < before[0] - 40.0             # 3 frames at ~1 m/s (or the odometry's 0.8 m/s) ahead


def test_an_outlier_is_gated_and_does_not_move_the_track() -> None:
    rng = np.random.default_rng(5)
    tr = Tracker(TrackingSettings(), TargetSettings())
    for k in range(30):
        st = tr.step(k * DT_MS, [_noisy(rng, 2000.0, 0.0, 61.0, 0.0)])
    before = st.target.pose()
    st = tr.step(30 * DT_MS, [Observation(VehiclePose(2150.0, 80.0, 61.0, 6.0), 1.0)])
    assert not st.updated_target
    assert st.target.pose().x_mm == pytest.approx(before.x_mm, abs=2.0)


def test_confirmation_and_drop() -> None:
    s = TrackingSettings(confirm_after=3, drop_after_ms=200.0)
    tr = Tracker(s, TargetSettings())
    m = Observation(VehiclePose(2000.0, 0.0, 61.0, 0.0))
    assert tr.step(0.0, [m]).target is None
    assert tr.step(DT_MS, [m]).target is None
    assert tr.step(2 * DT_MS, [m]).target is not None
    t = 2 * DT_MS
    while t < 2 * DT_MS + 200.0:
        t += DT_MS
        st = tr.step(t, [])
    st = tr.step(t + DT_MS, [])
    assert st.target is None and not st.tracks


def test_a_neighbour_never_replaces_the_target() -> None:
    rng = np.random.default_rng(6)
    tr = Tracker(TrackingSettings(drop_after_ms=400.0), TargetSettings(rule="forward"))
    for k in range(20):
        st = tr.step(k * DT_MS, [_noisy(rng, 2000.0, 40.0, 61.0, 0.0), _noisy(rng, 2000.0, 900.0, 61.0, 0.0)])
    target_id = st.target.id
    assert abs(st.target.pose().y_mm - 40.0) < 5.0
    # the target is occluded for 200 ms, only the neighbour is measured
    for k in range(20, 26):
        st = tr.step(k * DT_MS, [_noisy(rng, 2000.0, 900.0, 61.0, 0.0)])
        assert st.target is not None and st.target.id == target_id
    # the neighbour moves close to where the target was: association keeps them apart
    st = tr.step(26 * DT_MS, [_noisy(rng, 2000.0, 41.0, 61.0, 0.0), _noisy(rng, 2000.0, 900.0, 61.0, 0.0)])
    assert st.target.id == target_id and st.updated_target


def test_a_neighbour_seen_first_gives_way_to_the_pallet_the_rule_prefers() -> None:
    """The first frames of a rack approach may accept only a neighbour; once the pallet on the forward axis is
    confirmed and stays preferred by the switch margin for switch_after_frames steps, it becomes the target."""
    rng = np.random.default_rng(8)
    s = TrackingSettings()
    tr = Tracker(s, TargetSettings(rule="forward"))
    ids = []
    for k in range(30):
        ms = [_noisy(rng, 3000.0, 880.0, 61.0, 0.0)] + ([_noisy(rng, 3000.0, 30.0, 61.0, 0.0)] if k >= 10 else [])
        st = tr.step(k * DT_MS, ms)
        ids.append(st.target is not None and abs(st.target.pose().y_mm) < 100.0)
    first = ids.index(True)
    assert not any(ids[:first]) and all(ids[first:])
    assert first == 10 + s.confirm_after - 1 + s.switch_after_frames - 1


def test_no_target_switch_within_the_margin() -> None:
    """Two pallets about as near the axis as each other: the target keeps its place (no flip-flop)."""
    rng = np.random.default_rng(9)
    tr = Tracker(TrackingSettings(), TargetSettings(rule="forward"))
    for k in range(40):
        ms = [_noisy(rng, 2000.0, 120.0, 61.0, 0.0)] + ([_noisy(rng, 2500.0, -20.0, 61.0, 0.0)] if k >= 5 else [])
        st = tr.step(k * DT_MS, ms)
        assert k < 2 or abs(st.target.pose().y_mm - 120.0) < 20.0


@pytest.mark.parametrize("rule, expected", [("forward", 1), ("nearest", 2), ("leftmost", 0), ("rightmost", 2),
                                            ("expected", 0), ("index", 1)])
def test_target_rules(rule: str, expected: int) -> None:
    poses = [VehiclePose(2500.0, 700.0, 0, 0), VehiclePose(2000.0, 30.0, 0, 0), VehiclePose(1500.0, -600.0, 0, 0)]
    hint = TargetSettings(rule=rule, expected_lateral_mm=650.0, expected_distance_mm=2400.0, tolerance_mm=200.0,
                          index=1)
    assert select_target(poses, hint) == expected


def test_expected_position_outside_tolerance_selects_nothing() -> None:
    hint = TargetSettings(rule="expected", expected_lateral_mm=0.0, expected_distance_mm=4000.0, tolerance_mm=100.0)
    assert select_target([VehiclePose(2000.0, 0.0, 0, 0)], hint) is None


def test_odometry_halves_the_yaw_error_of_an_approach() -> None:
    """With the vehicle's motion known the filter averages the measurements as a constant instead of fitting
    a line through them: over many noisy approaches the yaw error of the last frame is about half as large."""
    errs: dict[bool, list[float]] = {False: [], True: []}
    for seed in range(40):
        for with_odo in (False, True):
            rng = np.random.default_rng(seed)
            tr = Tracker(TrackingSettings(), TargetSettings())
            odo = Odometry(speed_mm_s=1000.0) if with_odo else None
            for k in range(45):
                x_true = 3200.0 - 1000.0 * k / 30.0
                st = tr.step(k * DT_MS, [_noisy(rng, x_true, -20.0, 61.0, -3.0)], odo)
            errs[with_odo].append(abs(st.target.pose().yaw_deg + 3.0))
            if with_odo:
                assert abs(st.target.pose().x_mm - x_true) < 10.0
    rms = {k: math.sqrt(np.mean(np.square(v))) for k, v in errs.items()}
    assert rms[True] < 0.7 * rms[False], rms


def test_the_upper_pallet_of_a_stack_is_never_the_target() -> None:
    """A stack seen as two tracks one pallet height apart: the bottom one is the target even where the top one
    is nearer the forward axis and was confirmed first (its bottom pallet not yet seen): the target moves to the
    bottom at once, without the switch hysteresis, and a neighbour nearer the axis than the stack still wins."""
    rng = np.random.default_rng(12)
    s = TrackingSettings()
    tr = Tracker(s, TargetSettings(rule="forward"))
    for k in range(30):
        ms = [_noisy(rng, 2000.0, 10.0, 61.0 + 144.0, 0.0)]                   # the top, 10 mm off the axis
        if k >= 10:
            ms.append(_noisy(rng, 2000.0, 40.0, 61.0, 0.0))                     # the bottom, 40 mm off
        st = tr.step(k * DT_MS, ms)
        top = abs(st.target.pose().z_mm - 205.0) < 20.0 if st.target is not None else None
        if k < 10:
            assert k < s.confirm_after - 1 or top                               # alone, it is what is seen
        else:   # the bottom seen: the top never again (no target until the bottom's track is confirmed)
            assert top is not True and (top is False or k < 10 + s.confirm_after - 1)
    # a rack level above (1.5 m) is not a stack: the rule alone chooses between levels
    tr = Tracker(s, TargetSettings(rule="forward"))
    for k in range(10):
        st = tr.step(k * DT_MS, [_noisy(rng, 2000.0, 10.0, 1561.0, 0.0), _noisy(rng, 2000.0, 300.0, 61.0, 0.0)])
    assert abs(st.target.pose().z_mm - 1561.0) < 20.0


def test_a_stop_between_two_frames_is_measured_not_gated_out() -> None:
    """The vehicle reports 1 m/s at one frame and 0 at the next, having driven the whole interval: the motion in
    between is uncertain by half the speed change (appliance.tracking.interval_odometry), so the frame that
    shows the pallet 33 mm nearer updates the track. Before, the prediction (no motion, ~0.2 mm 1σ) gated every
    measurement of the stopped vehicle out and the tracked pose stayed 33 mm off while valid."""
    rng = np.random.default_rng(12)
    tr = Tracker(TrackingSettings(), TargetSettings())
    x, moving = 2500.0, Odometry(1000.0, 0.0)
    for k in range(40):
        st = tr.step(k * DT_MS, [_noisy(rng, x, 10.0, 61.0, 1.0)], moving)
        x -= 1000.0 * DT_MS / 1000.0
    stopped = Odometry(0.0, 0.0)
    errors = []
    for k in range(40, 55):                     # the truth moved in the interval before frame 40, then stands
        st = tr.step(k * DT_MS, [_noisy(rng, x, 10.0, 61.0, 1.0)], stopped)
        assert st.updated_target
        errors.append(abs(st.target.pose().x_mm - x))
    assert errors[0] < 20.0 and max(errors[3:]) < 3.0


def test_interval_odometry_is_the_mean_with_half_the_change_as_its_spread() -> None:
    from appliance.tracking import interval_odometry
    mean, spread = interval_odometry(Odometry(1000.0, 4.0), Odometry(0.0, 2.0))
    assert (mean.speed_mm_s, mean.yaw_rate_deg_s, spread.speed_mm_s, spread.yaw_rate_deg_s) == (500.0, 3.0, 500.0, 1.0)
    first, none = interval_odometry(None, Odometry(800.0, 1.0))
    assert first == Odometry(800.0, 1.0) and none == Odometry(0.0, 0.0)


def test_the_target_starts_from_the_frames_choice_and_an_unclear_frame_lets_it_go() -> None:
    """A neighbour accepted in every frame while the estimator chooses no target (the pallet in front only partly
    found: ``target_unclear``) is tracked but never becomes the target; the pallet the estimator chooses does,
    once its track is confirmed; an unclear frame releases a target at once."""
    rng = np.random.default_rng(21)
    s = TrackingSettings()
    tr = Tracker(s, TargetSettings(rule="forward"))
    neighbour = (3000.0, 900.0)
    for k in range(10):
        st = tr.step(k * DT_MS, [_noisy(rng, *neighbour, 61.0, 0.0)], chosen=None, unclear=k % 2 == 0)
        assert st.target is None
    assert any(t.confirmed for t in tr.tracks)                      # tracked all the same
    for k in range(10, 20):
        ms = [_noisy(rng, *neighbour, 61.0, 0.0), _noisy(rng, 3000.0, 20.0, 61.0, 0.0)]
        st = tr.step(k * DT_MS, ms, chosen=1)
        assert (st.target is None) == (k < 10 + s.confirm_after - 1)
        assert st.target is None or abs(st.target.pose().y_mm - 20.0) < 30.0
    st = tr.step(20 * DT_MS, [_noisy(rng, *neighbour, 61.0, 0.0)], chosen=0, unclear=True)
    assert st.target is None and tr.target() is None


def test_each_frames_yaw_is_weighed_by_the_sigma_the_estimator_gives_it() -> None:
    """A still pallet at 3 m whose frames alternate between a precise yaw (walls and deck edges agree: σ 0.15°)
    and a face seen alone (σ 2°, here 2° off): weighed by their own σ the track stays with the precise frames;
    weighed by the distance model alone it averages the two. Neither σ is taken as surer than the distance
    model allows (MEASURED_YAW_TRUST) and the fusion's σ is scaled up (MEASURED_YAW_SCALE)."""
    from appliance.tracking import MEASURED_YAW_SCALE, MEASURED_YAW_TRUST
    rng = np.random.default_rng(7)
    model = math.sqrt(measurement_noise(Observation(VehiclePose(3000.0, 0.0, 61.0, 0.0)))[3, 3])
    loose = measurement_noise(Observation(VehiclePose(3000.0, 0.0, 61.0, 0.0), yaw_sigma_deg=2.0))
    tight = measurement_noise(Observation(VehiclePose(3000.0, 0.0, 61.0, 0.0), yaw_sigma_deg=0.01))
    assert math.sqrt(loose[3, 3]) == pytest.approx(MEASURED_YAW_SCALE * 2.0)
    assert math.sqrt(tight[3, 3]) == pytest.approx(MEASURED_YAW_TRUST * model)
    errs: dict[bool, list[float]] = {True: [], False: []}
    for weighed in (True, False):
        tr = Tracker(TrackingSettings(), TargetSettings())
        for k in range(120):
            face_only = k % 2 == 1
            yaw = 2.0 if face_only else float(rng.normal(0.0, 0.1))
            sigma = (2.0 if face_only else 0.15) if weighed else math.nan
            st = tr.step(k * DT_MS, [Observation(VehiclePose(3000.0, 0.0, 61.0, yaw), 1.0, yaw_sigma_deg=sigma)])
            if k >= 30:
                errs[weighed].append(abs(st.target.pose().yaw_deg))
    assert np.percentile(errs[True], 95) < 0.25
    assert np.percentile(errs[False], 95) > 0.6
