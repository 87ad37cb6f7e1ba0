"""Several pallet types at once (issue 19, items 2-4): the config, the shared search, the type reported, the
tracker's type hysteresis, the PLC's "this type only", the fieldbus values, the mixed scenario and its metrics."""

from __future__ import annotations

import dataclasses

import pytest

from appliance.config import ConfigError, parse_config, resolve_pallet_types
from appliance.estimator import Estimator, slicing, types
from appliance.estimator.types import TypeFit, TypeSet, close_fit, union_limits
from appliance.metrics import type_metrics
from appliance.pallet_types import builtin, epal, epal_long
from appliance.settings import MIXED_TYPES, EstimatorSettings, Settings, TrackingSettings
from appliance.tracking import Observation, Tracker
from appliance.vehicle import VehiclePose
from drivers.simulator import SimulatedD415
from tests.conftest import untimed, untimed_estimator

UNTIMED = untimed_estimator()


def one_error(text: str) -> str:
    with pytest.raises(ConfigError) as exc:
        parse_config(text, "x.toml")
    assert len(exc.value.problems) == 1, exc.value.problems
    return str(exc.value.problems[0])


def shots(scenario: str, n: int, seed: int = 4242) -> list:
    with SimulatedD415(scenario, seed=seed, n_frames=n, noise="d415") as src:
        return list(src)


# --- config ------------------------------------------------------------------------------------------------------


def test_types_configure_several_and_type_becomes_the_first() -> None:
    s = parse_config('[pallet]\ntypes = ["epal", "epal-long", "cp1"]\n', "x.toml")
    assert s.pallet.type == "epal"
    assert [p.name for p in resolve_pallet_types(s.pallet)] == ["epal", "epal-long", "cp1"]
    s = parse_config('[pallet]\ntype = "cp1"\ntypes = ["cp1", "epal"]\n', "x.toml")     # both, agreeing
    assert [p.name for p in resolve_pallet_types(s.pallet)] == ["cp1", "epal"]
    assert [p.name for p in resolve_pallet_types(Settings().pallet)] == ["epal"]          # type alone


def test_types_problems_are_named_with_their_line() -> None:
    assert one_error('[pallet]\ntype = "cp1"\ntypes = ["epal", "cp1"]\n') == (
        'x.toml:2: pallet.type = "cp1" and pallet.types = ["epal", "cp1"] disagree: the first of pallet.types is '
        'the default target type; write pallet.type = "epal" or leave it out')
    assert one_error('[pallet]\ntypes = ["epal", "epall"]\n').startswith(
        'x.toml:2: pallet.types[1] = "epall": must be a built-in type')
    assert one_error('[pallet]\ntypes = ["epal", "cp1", "epal"]\n') == (
        'x.toml:2: pallet.types[2] = "epal": listed twice')
    assert one_error('[pallet]\ntypes = [3]\n') == "x.toml:2: pallet.types[0]: expected a string, got integer 3"


def test_the_slice_overlap_is_checked_for_the_widest_configured_face() -> None:
    # at 25 deg an 800 mm face needs 338 mm of overlap, a 1200 mm one 507 mm: 450 mm slices hold the first only
    msg = one_error('[pallet]\ntypes = ["epal", "epal-long"]\n[estimator]\nslice_depth_mm = 450\n')
    assert msg.startswith("x.toml:4: estimator.slice_depth_mm - estimator.slice_step_mm") and "'epal-long'" in msg
    parse_config('[pallet]\ntypes = ["epal", "eur6-long"]\n[estimator]\nslice_depth_mm = 450\n', "x.toml")


# --- the estimator ---------------------------------------------------------------------------------------------------


def test_one_set_of_slices_is_deep_enough_for_the_widest_face() -> None:
    s = EstimatorSettings()
    assert slicing.fitted_depth_mm(s, epal(), epal_long()) == slicing.fitted_depth_mm(s, epal_long()) == 610.0
    assert Estimator(s, pallets=[epal(), epal_long()]).settings.slice_depth_mm == 610.0
    assert Estimator(s, pallets=[epal(), builtin("eur6-long")]).settings.slice_depth_mm == 440.0
    with pytest.raises(ValueError):
        slicing.widest_face_mm([])


def test_union_limits_admit_every_types_pockets() -> None:
    assert union_limits([(10.0, 5.0, 40.0, 20.0), (12.0, 4.0, 60.0, 18.0)]) == (10.0, 4.0, 60.0, 20.0)
    assert union_limits([(10.0, 5.0, 40.0, 20.0)]) == (10.0, 5.0, 40.0, 20.0)


def test_a_type_set_restricts_to_a_configured_type_only() -> None:
    ts = TypeSet.build([epal(), builtin("cp1")])
    assert ts.names == ("epal", "cp1") and ts.default.pallet.name == "epal"
    only = ts.restricted("cp1")
    assert [m.pallet.name for m in only.active] == ["cp1"] and only.default.pallet.name == "cp1"
    assert only.named("epal").pallet.name == "cp1"              # not searched for: the default's
    assert only.restricted(None).active == ts.models
    with pytest.raises(ValueError, match="not configured"):
        ts.restricted("gma")
    with pytest.raises(ValueError, match="twice"):
        TypeSet.build([epal(), epal()])


def test_the_slices_are_searched_once_whatever_the_number_of_types() -> None:
    """Slicing and the hole rectangles run once per frame: a frame's slice record (``palletd inspect``) holds one
    entry per searched slice with one type or three of one face size (EPAL and EUR 6 long side: both 800 mm)."""
    frame = shots("type-epal", 1)[0]
    one, many = Estimator(UNTIMED, epal()), Estimator(UNTIMED, pallets=[epal(), builtin("eur6-long")])
    rec_one: list = []
    rec_many: list = []
    one.estimate(frame, frame.mount, record=rec_one)
    many.estimate(frame, frame.mount, record=rec_many)
    assert [z0 for z0, _ in rec_many] == [z0 for z0, _ in rec_one] and rec_one


@pytest.mark.parametrize("scenario, truth", [("type-epal", "epal"), ("type-eur6-long", "eur6-long"),
                                             ("type-cp1", "cp1")])
def test_the_type_that_fits_best_is_reported(scenario: str, truth: str) -> None:
    est = Estimator(UNTIMED, pallets=[builtin(t) for t in ("epal", "eur6-long", "cp1")])
    named = []
    for f in shots(scenario, 6):
        m = est.estimate(f, f.mount)
        if m.accepted:
            named.append(m.pallet_type)
            assert m.to_dict()["pallet_type"] == m.pallet_type
            assert m.type_fits[0].name == m.pallet_type
            assert all(c.pallet_type in ("epal", "eur6-long", "cp1") for c in m.candidates)
    assert len(named) >= 5 and named.count(truth) >= len(named) - 1, named


def test_one_type_reports_it_and_a_restriction_searches_that_type_only() -> None:
    frames = shots("type-cp1", 3)
    assert all(m.pallet_type in ("epal", None) for m in (Estimator(UNTIMED).estimate(f, f.mount) for f in frames))
    est = Estimator(UNTIMED, pallets=[epal(), builtin("cp1")])
    est.restrict("epal")
    assert all(c.pallet_type == "epal" for f in frames for c in est.estimate(f, f.mount).candidates)
    est.restrict(None)
    assert sum(est.estimate(f, f.mount).pallet_type == "cp1" for f in frames) >= 2


def test_faces_of_two_types_across_one_another_are_one_pallet() -> None:
    from appliance.estimator.types import faces_overlap, merge_faces
    from appliance.geometry import PalletPose

    eur6 = PalletPose(-678.0, -526.0, 2644.0, 12.9)
    across = PalletPose(-345.0, -523.0, 2560.0, 16.0)        # an EPAL registered across it and the gap beside it
    assert faces_overlap(eur6, 800.0, across, 800.0) and faces_overlap(across, 800.0, eur6, 800.0)
    beside = PalletPose(-678.0 + 950.0, -526.0, 2644.0, 0.0)  # the next pallet, 150 mm apart
    assert not faces_overlap(PalletPose(-678.0, -526.0, 2644.0, 0.0), 800.0, beside, 800.0)
    on_top = PalletPose(-678.0, -526.0 - 144.0, 2644.0, 12.9)
    assert not faces_overlap(eur6, 800.0, on_top, 800.0)      # a stack: another height
    behind = PalletPose(-678.0, -526.0, 2644.0 + 400.0, 12.9)
    assert not faces_overlap(eur6, 800.0, behind, 800.0)
    items = [("epal", across, 0.64), ("eur6-long", eur6, 1.43), ("cp3", PalletPose(515.0, -503.0, 2346.0, 13.4), 1.5)]
    kept = merge_faces(items, lambda i: i[1], lambda i: 800.0 if i[0] != "cp3" else 1140.0, lambda i: (-i[2],))
    assert [i[0] for i in kept] == ["cp3", "eur6-long"]


def test_two_alike_fits_are_unclear() -> None:
    fits = types.type_fits([TypeFit("epal", 1.00), TypeFit("eur6-long", 0.97), TypeFit("epal", 0.5)])
    assert [f.name for f in fits] == ["epal", "eur6-long"] and close_fit(fits)
    assert not close_fit(types.type_fits([TypeFit("epal", 1.0), TypeFit("eur6-long", 0.8)]))
    assert not close_fit((TypeFit("epal", 1.0),))


def test_fits_of_half_matched_templates_are_unclear_within_their_noise() -> None:
    """Q counts matched template points: where half of them are matched (a D415 beyond ~2 m) two alike faces' Q
    differ by more than TYPE_MARGIN with the wrong one ahead (type-eur2-long seed 4242 frame 5: EPAL long side
    0.856 at fitness 0.51 against EUR 2's 0.747); well matched, the same gap tells them apart."""
    from appliance.estimator.types import TYPE_MARGIN, fit_margin
    assert fit_margin(1.0) == TYPE_MARGIN and fit_margin(0.9) == TYPE_MARGIN
    assert fit_margin(0.5) == pytest.approx(types.TYPE_NOISE) and fit_margin(0.3) > fit_margin(0.5)
    far = (TypeFit("epal-long", 1.0, 0.5), TypeFit("eur2-long", 0.92, 0.47))
    near = (TypeFit("epal-long", 1.0, 0.92), TypeFit("eur2-long", 0.92, 0.9))
    assert close_fit(far) and not close_fit(near)


# --- the tracker's type hysteresis -----------------------------------------------------------------------------------


def _observe(tracker: Tracker, t_ms: float, ptype: str, unclear: bool = False) -> None:
    tracker.step(t_ms, [Observation(VehiclePose(2000.0, 0.0, 72.0, 0.0), 2.0, ptype, unclear)])


def test_a_confirmed_track_keeps_its_type_until_another_wins_clearly_for_several_frames() -> None:
    settings = dataclasses.replace(TrackingSettings(), type_switch_frames=4)
    tracker = Tracker(settings, Settings().target)
    t = 0.0
    for _ in range(settings.confirm_after):
        _observe(tracker, t, "epal")
        t += 33.0
    track = tracker.tracks[0]
    assert track.confirmed and track.pallet_type == "epal" and not track.type_unclear
    for k in range(3):                                  # another type, clearly, but not yet long enough
        _observe(tracker, t, "eur6-long")
        t += 33.0
        assert track.pallet_type == "epal" and track.type_unclear, k
    _observe(tracker, t, "eur6-long", unclear=True)    # an unclear frame starts the count again
    t += 33.0
    for _ in range(3):
        _observe(tracker, t, "eur6-long")
        t += 33.0
    assert track.pallet_type == "epal"
    _observe(tracker, t, "eur6-long")
    assert track.pallet_type == "eur6-long" and not track.type_unclear
    _observe(tracker, t + 33.0, "eur6-long", unclear=True)
    assert track.pallet_type == "eur6-long" and track.type_unclear


def test_an_unconfirmed_track_follows_its_observations() -> None:
    tracker = Tracker(TrackingSettings(), Settings().target)
    _observe(tracker, 0.0, "epal")
    _observe(tracker, 33.0, "cp1")
    assert not tracker.tracks[0].confirmed and tracker.tracks[0].pallet_type == "cp1"


# --- the pipeline, the replay line and the PLC ---------------------------------------------------------------------


def _three_types(settings: Settings) -> Settings:
    three = ["epal", "eur6-long", "cp1"]
    return dataclasses.replace(settings, pallet=dataclasses.replace(settings.pallet, types=three))


def test_the_replay_line_and_the_snapshot_name_the_type() -> None:
    from appliance.pipeline import Pipeline

    settings = untimed(_three_types(Settings()))
    pipe = Pipeline(settings, epal())
    assert pipe.estimator.types.names == ("epal", "eur6-long", "cp1")
    with SimulatedD415("still", seed=8, n_frames=12, noise="d415") as src:
        results = [pipe.process(f) for f in src]
    lines = [r.record() for r in results]
    assert all({"pallet_type", "type_unclear", "tracked_type"} <= set(obj) for obj in lines)
    tracked = [(obj["tracked_type"], r.snapshot) for obj, r in zip(lines, results, strict=True) if obj["tracked"]]
    assert tracked and all(t == "epal" and s.pallet_type == 0 and s.tracked_valid for t, s in tracked)
    assert Pipeline(settings, builtin("cp1")).estimator.types.names == ("cp1",)   # another default: it alone


def test_the_plc_restricts_to_a_configured_type_without_a_rebuild_and_255_is_every_type() -> None:
    from appliance.appliance import Appliance
    from appliance.service import ServiceNotifier
    from fieldbus.schema import PALLET_TYPE_ALL

    src = SimulatedD415(scenario="type-cp1", seed=8, n_frames=8, noise="d415")
    src.open()
    app = Appliance(untimed(_three_types(Settings())), src, notifier=ServiceNotifier(environ={}))
    assert app.commands.latest().pallet_type == PALLET_TYPE_ALL
    pipeline = app.pipeline
    frames = iter(src)
    app.commands.apply("modbus", {"pallet_type": app.types.index("cp1")})
    app._process(next(frames))
    assert app.pipeline is pipeline and [m.pallet.name for m in pipeline.estimator.types.active] == ["cp1"]
    app.commands.apply("modbus", {"pallet_type": PALLET_TYPE_ALL})
    app._process(next(frames))
    assert app.pipeline is pipeline and len(pipeline.estimator.types.active) == 3
    app.commands.apply("modbus", {"pallet_type": app.types.index("gma")})     # not configured: its own pipeline
    app._process(next(frames))
    assert app.pipeline is not pipeline and app.pipeline.estimator.types.names == ("gma",)
    app.commands.apply("modbus", {"pallet_type": app.types.index("epal")})    # configured again: rebuilt, epal only
    app._process(next(frames))
    assert app.pipeline.estimator.types.names == ("epal", "eur6-long", "cp1")
    assert [m.pallet.name for m in app.pipeline.estimator.types.active] == ["epal"]


def test_one_configured_type_keeps_its_index_as_the_start_value() -> None:
    from appliance.appliance import Appliance
    from appliance.service import ServiceNotifier

    src = SimulatedD415(scenario="floor", seed=8, n_frames=1)
    src.open()
    app = Appliance(Settings(), src, notifier=ServiceNotifier(environ={}))
    assert app.commands.latest().pallet_type == app.types.index("epal") == 0


# --- the mixed scenario and its metrics ---------------------------------------------------------------------------


def test_the_mixed_scenario_shows_several_types_and_a_rack_and_its_truth_names_them() -> None:
    truths = [f.ground_truth["pallets"] for f in SimulatedD415("mixed", seed=4242, n_frames=12, noise="ideal")]
    assert all(p["type"] in MIXED_TYPES for ps in truths for p in ps)
    assert any(len({p["type"] for p in ps}) >= 2 for ps in truths)             # types side by side
    assert len({p["type"] for ps in truths for p in ps if p["target"]}) >= 3   # targets of several types
    # a third of the scenes: the target on a rack beam, neighbours of narrower types beside it
    from appliance.geometry import d415_intrinsics
    from drivers.simulator.scenarios import View, mixed, scenario_rng

    scenes = [mixed(scenario_rng("mixed", 4242, k), View.of(d415_intrinsics(848, 480)))[0] for k in range(12)]
    racked = [sc for sc in scenes if any(p.target and p.underside_mm > 100.0 for p in sc.pallets)]
    assert 2 <= len(racked) <= 8
    for sc in racked:
        target = next(p for p in sc.pallets if p.target)
        assert all(p.ptype.face_width_mm <= target.ptype.face_width_mm for p in sc.pallets)


def test_type_metrics_count_the_accepted_frames_naming_the_true_pallets_type() -> None:
    pose = {"x_mm": 0.0, "y_mm": 300.0, "z_mm": 2000.0, "yaw_deg": 0.0}
    other = {**pose, "x_mm": 1000.0}
    truth = {**pose, "type": "epal", "others": [{**other, "type": "cp1"}]}

    def line(ptype: str, at: dict, tracked: str | None = None) -> dict:
        return {"accepted": True, "pallet": at, "pallet_type": ptype, "tracked": pose if tracked else None,
                "tracked_type": tracked}

    rows = [(line("epal", pose, "epal"), truth), (line("eur6-long", pose, "epal"), truth),
            (line("cp1", other, "eur6-long"), truth),                           # another pallet, its type right
            (line("epal", {**pose, "x_mm": 500.0}), truth)]                      # no true pallet there: not judged
    m = type_metrics(rows)
    assert m["type_right_rate"] == pytest.approx(2 / 3, abs=1e-4) and m["type_judged_frames"] == 3
    assert m["type_wrong_not_unclear"] == 1
    assert m["tracked_type_right_rate"] == pytest.approx(2 / 3, abs=1e-4) and m["tracked_type_changes"] == 1
    assert type_metrics([({"accepted": True, "pallet": pose}, truth)])["type_right_rate"] is None


def test_a_pallet_only_the_front_view_finds_is_found_beside_another_types_pockets() -> None:
    """mixed seed 777 frame 5: a CP1 (the target) that only the front view finds, beside an EUR 6 whose pockets
    pass the EPAL's geometry. The front view runs only where no whole pockets were found; here the EPAL's were,
    so without the search for the skipped types where the answer is no target (``Estimator._with_skipped``) the
    frame said ``target_unclear`` (docs/tuning.md, "Several pallet types at once"). Without the small holes filled:
    filled, the EUR 6, whose face is not wholly in the image, is found and accepted as well, and the forward rule
    prefers it (docs/tuning.md, "Small holes filled for the estimator")."""
    import dataclasses
    with SimulatedD415("mixed", seed=777, n_frames=6, noise="d415-real") as src:
        frame = list(src)[5]
    assert [p["type"] for p in frame.ground_truth["pallets"] if p["target"]] == ["cp1"]
    m = Estimator(dataclasses.replace(UNTIMED, fill_holes=False), pallets=[epal(), builtin("cp1")]).estimate(
        frame, frame.mount)
    assert m.accepted and m.pallet_type == "cp1" and "Front view match" in m.timings_ms


def test_a_target_is_challenged_by_the_types_the_front_view_skipped() -> None:
    """mixed seed 602 frame 20: an EPAL-long ahead between an EUR 6 and a CP1. The CP1's and the EUR 6's pockets
    pair, so the front view, which would find the EPAL-long's face, is skipped; two CP1 faces fitted across the
    EPAL-long and its neighbours pass the gate, and one 453 mm beside the EPAL-long was the target. Matched on its
    plane, the EPAL-long's face fits better and stands in it; registered there it is accepted and collides with
    the ghost: ``target_unclear``, both candidates."""
    with SimulatedD415("mixed", seed=602, n_frames=21, noise="d415-real") as src:
        frame = list(src)[20]
    assert [p["type"] for p in frame.ground_truth["pallets"] if p["target"]] == ["epal-long"]
    m = Estimator(UNTIMED, pallets=[builtin(t) for t in MIXED_TYPES]).estimate(frame, frame.mount)
    assert (m.found, m.accepted, m.reason) == (True, False, "target_unclear") and "Front view match" in m.timings_ms
    ghost = [c for c in m.candidates if c.accepted and c.pallet_type == "cp1"]
    rival = [c for c in m.candidates if c.accepted and c.pallet_type == "epal-long"]    # only the challenge saw it
    assert ghost and rival and min(abs(g.pose.x_mm - rival[0].pose.x_mm) for g in ghost) > 400.0


def test_an_approach_keeps_the_tracked_type_with_its_near_twin_configured_first() -> None:
    """An EPAL approached with the EUR 6's 800 mm side (its near twin) configured first: every accepted frame names
    the EPAL and the tracked target's type never changes."""
    from appliance.pipeline import Pipeline

    base = untimed(Settings())
    settings = dataclasses.replace(base, pallet=dataclasses.replace(base.pallet, type="eur6-long",
                                                                    types=["eur6-long", "epal"]))
    pipe = Pipeline(settings, builtin("eur6-long"))
    with SimulatedD415("approach", seed=32, n_frames=24, noise="d415") as src:
        lines = [pipe.process(f).record() for f in src]
    accepted = [obj["pallet_type"] for obj in lines if obj["accepted"]]
    tracked = [obj["tracked_type"] for obj in lines if obj["tracked_type"] is not None]
    assert len(accepted) >= 20 and set(accepted) == {"epal"}
    assert tracked and set(tracked) == {"epal"}
