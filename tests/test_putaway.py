"""Put-away (issue 20): the bay scenes' truth, the beam and the volume check on simulated frames through the real
code, and ``palletd replay/evaluate --mode``. The accuracy over many seeds is ``benchmarks/accuracy.py --group
putaway``; these few frames check that each part does its job."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from appliance.cli import main
from appliance.pallet_types import epal
from appliance.putaway.boxes import YawBox, overlap_mm, volume_state
from appliance.putaway.metrics import truth_edge
from appliance.putaway.rack import TOP_SURFACE_BEHIND_MM, _top_surface
from appliance.putaway.stage import PutawayStage
from appliance.settings import PUTAWAY_SCENARIOS, MountSettings, Settings
from appliance.vehicle import VehicleFrame
from drivers.simulator import SimulatedD415, write_recording
from tests.mbpoll import mbpoll, mbpoll_missing


def _vf(frame) -> VehicleFrame:
    m = frame.mount
    return VehicleFrame(MountSettings(height_mm=m.height_mm, pitch_deg=m.pitch_deg, roll_deg=m.roll_deg))


def test_overlap_of_turned_boxes() -> None:
    box = YawBox((0.0, -100.0, 0.0), (1000.0, 0.0, 1000.0), 0.0, (0.0, 0.0, 0.0))
    inside = YawBox((100.0, -80.0, 100.0), (300.0, -20.0, 200.0), 30.0, (0.0, 0.0, 0.0)).corners()
    w, h = overlap_mm(inside, box)
    assert h == pytest.approx(60.0) and 80.0 < w < 200.0
    sliver = YawBox((990.0, -50.0, 0.0), (1100.0, 0.0, 500.0), 0.0, (0.0, 0.0, 0.0)).corners()
    assert overlap_mm(sliver, box)[0] == pytest.approx(10.0)
    assert volume_state([sliver], box) == "marginal" and volume_state([inside], box) == "occupied"
    away = YawBox((2000.0, -50.0, 0.0), (2100.0, 0.0, 500.0), 0.0, (0.0, 0.0, 0.0)).corners()
    assert volume_state([away], box) == "empty"


@pytest.mark.parametrize("scenario", PUTAWAY_SCENARIOS)
def test_bay_scenes_carry_the_beam_and_what_the_drop_volume_holds(scenario: str) -> None:
    for frame in SimulatedD415(scenario, seed=21, n_frames=2):
        pa = frame.ground_truth["putaway"]
        m = frame.mount
        top = m.height_mm - pa["beam"]["y_mm"]
        assert 300.0 <= top <= 3000.0 and top == pytest.approx(pa["beam_top_mm"], abs=0.1)
        assert 1000.0 <= pa["vehicle"]["beam_x_mm"] <= 3100.0 and abs(pa["beam"]["yaw_deg"]) <= 8.0
        assert pa["clear_width_mm"] > 800.0
        assert (frame.depth > 0).mean() > 0.3
        expected = {"bay-empty": ("empty", "marginal"), "bay-occupied": ("occupied",),
                    "bay-debris": ("occupied",)}[scenario]
        assert pa["drop_volume"]["state"] in expected
        # the truth's edge on the forward axis is the vehicle-frame beam the truth states
        edge, _ = truth_edge(frame.ground_truth, _vf(frame))
        v = _vf(frame).point_from_level(edge)
        assert v[0] == pytest.approx(pa["vehicle"]["beam_x_mm"], abs=0.5) and v[1] == pytest.approx(0.0, abs=0.5)


@pytest.mark.parametrize("noise", ["d415", "d415-real"])
def test_beam_and_volume_on_simulated_frames(noise: str) -> None:
    """The beam within a few mm (issue 20: 10 mm at p95), and never "free" on an occupied volume."""
    height_mm = 10.0
    stage = PutawayStage(Settings(), epal())
    seen_states = {}
    for scenario in PUTAWAY_SCENARIOS:
        for frame in SimulatedD415(scenario, seed=31, n_frames=2, noise=noise):
            r = stage.process(frame, frame.mount, _vf(frame), "volume")
            pa = frame.ground_truth["putaway"]
            assert r.beam is not None, f"{scenario} {frame.frame_number}: no beam"
            assert abs(r.beam.x_mm - pa["vehicle"]["beam_x_mm"]) < 15.0
            assert abs(r.beam.z_mm - pa["vehicle"]["beam_z_mm"]) < height_mm
            assert abs(r.beam.yaw_deg - pa["vehicle"]["beam_yaw_deg"]) < 0.6
            if pa["drop_volume"]["state"] == "occupied":
                assert r.volume.state != "free", f"{scenario} {frame.frame_number}: free on occupied"
            seen_states.setdefault(scenario, set()).add(r.volume.state)
    assert "occupied" in seen_states["bay-occupied"] and "occupied" in seen_states["bay-debris"]


@pytest.mark.parametrize("seed, index", [(100, 2), (101, 9), (101, 18)])
def test_top_edge_where_the_d4xx_fills_the_gap_above_the_beam(seed: int, index: int) -> None:
    """Empty bays seen from 2.5-3 m where the see-through gap between the front beam's top and the rear beam is
    a few px: d415-real fills it with the front beam's depth and the face's top read 30-37 mm high before the top
    edge came from the beam's top surface (docs/tuning.md, "Put-away: the top edge from the beam's top
    surface")."""
    frame = SimulatedD415("bay-empty", seed=seed, n_frames=index + 1, noise="d415-real").frame(index)
    r = PutawayStage(Settings(), epal()).process(frame, frame.mount, _vf(frame), "rack")
    assert r.beam is not None
    assert abs(r.beam.z_mm - frame.ground_truth["putaway"]["vehicle"]["beam_z_mm"]) < 6.0


def test_top_surface_is_the_lowest_sharp_peak_behind_the_face() -> None:
    """_top_surface: of two sharp peaks of heights behind the face plane (the fattened rows above, the top surface
    under them), the lower one, even when the upper is fuller; none on the face's noise floor alone, nor for a
    bump the noise makes."""
    rng = np.random.default_rng(7)
    behind = float(np.mean(TOP_SURFACE_BEHIND_MM))
    floor_y = rng.uniform(300.0, 420.0, 400)                   # the face's noise, 28-80 mm behind its plane
    fattened = rng.normal(330.0, 1.0, 120)
    surface = rng.normal(362.0, 1.5, 70)
    y = np.concatenate([floor_y, fattened, surface])
    dist = np.full(y.shape, behind)
    got = _top_surface(dist, y, 300.0, 420.0, 370.0)
    assert got is not None and abs(got - 362.0) < 2.0
    assert _top_surface(np.full(floor_y.shape, behind), floor_y, 300.0, 420.0, 370.0) is None
    bump = np.concatenate([floor_y, rng.normal(400.0, 1.0, 12)])
    assert _top_surface(np.full(bump.shape, behind), bump, 300.0, 420.0, 370.0) is None
    # on the face plane, not behind it: not a top surface
    assert _top_surface(np.zeros(y.shape), y, 300.0, 420.0, 370.0) is None


@pytest.mark.parametrize("index", [6, 24])
def test_a_neighbours_load_grown_into_an_empty_volume_leaves_it_free(index: int) -> None:
    """bay-empty seed 31337: the drop volume is empty and seen 90 %, but the neighbouring slot's load beside it,
    widened by the D4xx's fattening, put 12-13 points within 27 mm of its side; those read "occupied" before the
    side sliver was left out (volume.SIDE_GROWTH_PX)."""
    frame = SimulatedD415("bay-empty", seed=31337, n_frames=index + 1, noise="d415-real").frame(index)
    assert frame.ground_truth["putaway"]["drop_volume"]["state"] == "empty"
    r = PutawayStage(Settings(), epal()).process(frame, frame.mount, _vf(frame), "volume")
    assert r.volume is not None and r.volume.seen_fraction >= 0.8
    assert r.volume.state == "free"


def test_a_volume_hidden_at_its_front_by_something_standing_before_it_is_not_free() -> None:
    """bay-debris seed 2718 frame 56: a person stands on the floor in front of the bay, the back of them 70 mm into
    the drop volume's front (occupied). The camera sees their front, 400 mm ahead of the volume: no point inside,
    81 % of the volume seen, once "free". Their body hides part of the volume's front layer: unknown."""
    frame = SimulatedD415("bay-debris", seed=2718, n_frames=57, noise="d415-real").frame(56)
    assert frame.ground_truth["putaway"]["drop_volume"]["state"] == "occupied"
    r = PutawayStage(Settings(), epal()).process(frame, frame.mount, _vf(frame), "volume")
    assert r.volume is not None and r.volume.seen_fraction >= 0.8 and r.volume.points == 0
    assert r.volume.front_occluded_fraction > 0.05
    assert r.volume.state == "unknown"


def test_the_front_layer_is_the_near_samples_of_the_box() -> None:
    """Two 75 mm sample layers along the box's depth from its near face (local z lo), whatever its width and height;
    a box thinner than one layer has its one layer."""
    from appliance.putaway import volume

    box = YawBox((0.0, -150.0, 0.0), (300.0, 0.0, 450.0), 20.0, (100.0, 50.0, 2000.0))
    local = box.to_local(volume._grid(box))
    front = volume._front_layer(box)
    assert front.shape == (len(local),)
    assert np.array_equal(front, local[:, 2] < volume.FRONT_LAYER_MM)
    assert front.sum() == 4 * 2 * 2     # 4 across, 2 high, 2 of 6 layers deep
    thin = YawBox((0.0, -150.0, 0.0), (300.0, 0.0, 30.0), 0.0, (0.0, 0.0, 2000.0))
    assert volume._front_layer(thin).all()


@pytest.mark.parametrize("scenario, seed, index", [
    # the level below's loads showed their top edge 516 mm under the beam, longer in view than the beam
    ("bay-debris", 4242, 31),
    # the front beam's bands refused, the rear beam's (1049 mm behind) was taken
    ("bay-debris", 4242, 40),
    # pallets on the beam joined its band: the top edge was read on their deck, 144 mm high, and the default
    # volume, put on top of the pallet in the bay, read free
    ("bay-occupied", 31337, 47),
])
def test_the_drop_beam_not_a_lower_loads_edge_nor_the_pallets_on_it(scenario: str, seed: int, index: int) -> None:
    frame = SimulatedD415(scenario, seed=seed, n_frames=index + 1, noise="d415-real").frame(index)
    truth = frame.ground_truth["putaway"]
    r = PutawayStage(Settings(), epal()).process(frame, frame.mount, _vf(frame), "volume")
    assert r.beam is not None
    assert abs(r.beam.z_mm - truth["vehicle"]["beam_z_mm"]) < 10.0
    assert abs(r.beam.x_mm - truth["vehicle"]["beam_x_mm"]) < 10.0
    if truth["drop_volume"]["state"] == "occupied":
        assert r.volume is not None and r.volume.state == "occupied"


def test_no_beam_in_a_hall_without_racks() -> None:
    stage = PutawayStage(Settings(), epal())
    for frame in SimulatedD415("loaded", seed=8, n_frames=3, noise="d415-real"):
        assert stage.process(frame, frame.mount, _vf(frame), "rack").beam is None


def test_unseen_volume_is_never_free() -> None:
    """A PLC box over an empty bay's drop slot is free; the same box with the depth wiped out above the carried
    pallet holds nothing and is seen by nothing: unknown, never free."""
    from dataclasses import replace

    from appliance.putaway.stage import VehicleBox
    frame = SimulatedD415("bay-empty", seed=3, n_frames=1).frame(0)
    stage = PutawayStage(Settings(), epal())
    beam = stage.process(frame, frame.mount, _vf(frame), "rack").beam
    assert beam is not None
    # the drop slot in the vehicle frame, kept 100 mm inside the default box (the beam is square within 1 deg)
    stage.plc_box = VehicleBox(beam.x_mm + 550.0, beam.drop_y_mm, beam.z_mm + 60.0, 1100.0, 700.0, 800.0,
                               beam.yaw_deg)
    r = stage.process(frame, frame.mount, _vf(frame), "volume")
    assert r.volume.state == "free" and r.volume.seen_fraction >= 0.8
    depth = frame.depth.copy()
    depth[: int(0.8 * depth.shape[0])] = 0
    blind = stage.process(replace(frame, depth=depth), frame.mount, _vf(frame), "volume")
    assert blind.volume.state == "unknown" and blind.volume.seen_fraction < 0.2


def test_replay_and_evaluate_modes(tmp_path, capsys) -> None:
    rec = tmp_path / "bay"
    write_recording("bay-debris", 2, 41, rec)
    assert main(["replay", str(rec), "--mode", "volume"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert len(lines) == 2 and all(x["mode"] == "volume" and x["volume"]["state"] in ("free", "occupied", "unknown")
                                   for x in lines)
    assert main(["evaluate", str(rec), "--mode", "rack", "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["frames_with_bay"] == 2 and m["found"] == 2 and m["height_error_mm"]["max"] < 25.0
    assert m["wrong_beams"] == 0
    assert main(["evaluate", str(rec), "--mode", "volume", "--json"]) == 0
    v = json.loads(capsys.readouterr().out)
    assert v["free_on_occupied"] == 0 and v["frames"] == 2
    assert not math.isnan(v["unknown_rate"])
    assert np.isfinite(m["distance_error_mm"]["p95"])


def test_a_beam_found_more_than_50_mm_off_is_counted_wrong() -> None:
    """Percentiles hide a few beams of another level or a load's edge (300-500 mm off in 4 of 240 report frames,
    docs/tuning.md): score_rack counts every beam more than WRONG_BEAM_MM off in height or distance."""
    from appliance.putaway.metrics import WRONG_BEAM_MM, score_rack

    frame = SimulatedD415("bay-debris", seed=41, n_frames=1, noise="d415-real").frame(0)
    line = PutawayStage(Settings(), epal()).process(frame, frame.mount, _vf(frame), "rack").record()
    assert score_rack([(line, frame.ground_truth)], Settings())["wrong_beams"] == 0
    for key in ("z_mm", "x_mm"):
        off = {**line, "beam": {**line["beam"], key: line["beam"][key] + WRONG_BEAM_MM + 10.0}}
        m = score_rack([(off, frame.ground_truth), (line, frame.ground_truth)], Settings())
        assert m["wrong_beams"] == 1 and m["found"] == 2


@mbpoll_missing
def test_the_plc_switches_mode_over_modbus_and_reads_the_putaway_registers() -> None:
    """The appliance on simulated bay frames, its Modbus server real: mbpoll writes ``mode`` = volume, reads the
    put-away block (flags, beam, drop point, seen fraction) and the cleared pick flags, then switches back."""
    from dataclasses import replace

    from appliance.appliance import Appliance
    from appliance.service import ServiceNotifier
    from fieldbus.encode import decode_input_registers
    from fieldbus.schema import COMMANDS_BY_NAME, MODES, PUTAWAY_BITS, input_register_count

    src = SimulatedD415("bay-occupied", seed=61, n_frames=4, noise="d415-real")
    src.open()
    settings = Settings()
    settings = replace(settings, modbus=replace(settings.modbus, enabled=True, port=0))
    app = Appliance(settings, src, notifier=ServiceNotifier(environ={}))
    app.start_fieldbus()
    port = app.publishers[0].port
    try:
        frames = list(src)
        app._process(frames[0])                                # pick mode: no put-away flag
        n = input_register_count()
        rc, out, regs = mbpoll(port, "-t", "3", "-r", "0", "-c", str(n))
        assert rc == 0, out
        assert regs[30] == 0 and regs[29] == MODES.index("pick")
        rc, out, _ = mbpoll(port, "-t", "4", "-r", str(COMMANDS_BY_NAME["mode"].register),
                            write=(MODES.index("volume"),))
        assert rc == 0, out
        for frame in frames[1:3]:
            app._process(frame)
        rc, out, regs = mbpoll(port, "-t", "3", "-r", "0", "-c", str(n))
        assert rc == 0, out
        values = decode_input_registers([regs[i] & 0xFFFF for i in range(n)])
        bits = {b.name: bool(int(values["putaway_flags"]) >> b.bit & 1) for b in PUTAWAY_BITS}
        assert values["putaway_mode"] == MODES.index("volume") and values["putaway_age"] == 0
        assert bits["beam_valid"] and bits["volume_valid"] and bits["volume_occupied"] and not bits["volume_free"]
        truth = frames[2].ground_truth["putaway"]["vehicle"]
        assert abs(values["beam_x"] - truth["beam_x_mm"]) < 15.0
        assert values["drop_x"] == pytest.approx(values["beam_x"] - Settings().putaway.overhang_mm, abs=2.0)
        assert int(values["status"]) & 0b11111 == 0                # the pick flags stay cleared
        assert values["sequence"] == 3
        # a PLC box behind the vehicle (FC16 over box_source .. box_yaw): nothing of it seen, so never free
        box = COMMANDS_BY_NAME["box_source"].register
        rc, out, _ = mbpoll(port, "-t", "4", "-r", str(box), write=(1, (-2000) & 0xFFFF, 0, 0, 1000, 1000, 1000, 0))
        assert rc == 0, out
        app._process(frames[3])
        rc, out, regs = mbpoll(port, "-t", "3", "-r", "30")
        flags = {b.name: bool(regs[30] >> b.bit & 1) for b in PUTAWAY_BITS}
        assert rc == 0 and flags["volume_valid"] and flags["volume_unknown"] and not flags["volume_free"], out
        app.commands.apply("can", {"mode": MODES.index("pick")})
        app._process(frames[0])
        rc, out, regs = mbpoll(port, "-t", "3", "-r", "30")
        assert rc == 0 and regs[30] == 0, out
    finally:
        app.shutdown()


def test_the_cost_benchmark_runs_and_prints_its_table() -> None:
    """benchmarks/bench_putaway.py on 1 frame a scene and seed (the numbers are the benchmark's, not this test's;
    its main() also pins the process, which a test should not)."""
    from benchmarks import bench_putaway
    result = bench_putaway.run(1)
    out = bench_putaway.table(result)
    assert result["frames"] == len(bench_putaway.SCENES) * len(bench_putaway.SEEDS)
    for part in ("| rack |", "| volume |", "| cloud |", "| beam |", "| volume check |"):
        assert part in out


def test_the_cost_benchmark_times_a_git_revision_beside_this_tree() -> None:
    """``bench_putaway --against REV``: REV's finder and volume check (here HEAD's) and this tree's, a row per code
    and mode (numbers are the benchmark's)."""
    from benchmarks import bench_putaway
    result = bench_putaway.run_against(1, "HEAD", passes=1)
    out = bench_putaway.table(result)
    for row in ("| HEAD rack |", "| HEAD volume |", "| this tree rack |", "| this tree volume |"):
        assert row in out
    assert all(s["min"] > 0.0 for s in result["ms"].values())
    assert f"on {result['identical_frames']} of {result['frames']} frames" in out
    # the field-by-field comparison it counts with: exact, arrays by value and dtype
    a = {"beam": {"x_mm": 1.0, "edge_level": np.array([1.0, 2.0])}, "volume": None}
    assert bench_putaway._equal(a, {"beam": {"x_mm": 1.0, "edge_level": np.array([1.0, 2.0])}, "volume": None})
    assert not bench_putaway._equal(a, {"beam": {"x_mm": 1.0 + 1e-12, "edge_level": np.array([1.0, 2.0])},
                                        "volume": None})
    assert not bench_putaway._equal(a, {"beam": {"x_mm": 1.0, "edge_level": np.array([1.0, 2.0], np.float32)},
                                        "volume": None})
    assert not bench_putaway._equal(a, {"beam": None, "volume": None})


def test_a_put_away_frame_error_line_has_the_keys_of_every_put_away_line() -> None:
    """``palletd replay --mode rack``: a frame the source could not deliver is a line with the same keys as a
    processed one (a reader never tests for one), nothing found, the beam's age where it was."""
    from appliance.config import resolve_pallet_type
    from appliance.pipeline import Pipeline
    from drivers.base import FrameError

    s = Settings()
    pipe = Pipeline(s, resolve_pallet_type(s.pallet))
    with SimulatedD415("bay-empty", seed=3, n_frames=1) as src:
        line = pipe.process_putaway(next(iter(src)), "rack").record()
    error = pipe.putaway_frame_error(FrameError(1, "corrupt"), "rack")
    assert set(error.record()) == set(line) and error.beam is None and error.age == line["age"]


def test_fast_helpers_match_numpy() -> None:
    """The cost cuts' helpers give numpy's own answers bit for bit: the percentile on one partition, the sort by
    segment and height as one key sort, the volume's cell counts by bincount and by np.unique."""
    from appliance.estimator.stats import percentiles
    from appliance.putaway.rack import _sorted_by_segment
    from appliance.putaway.volume import _cell_counts
    rng = np.random.default_rng(20)
    for n in (1, 2, 3, 31, 500, 4001):
        for dtype in (np.float32, np.float64):
            v = rng.normal(300.0, 80.0, n).astype(dtype)
            for q in ((2.0, 98.0), (75.0,), (0.0, 100.0), (1.0, 99.0), (99.0,)):
                got, want = percentiles(v, q), np.percentile(v, q)
                assert got.dtype == want.dtype and np.array_equal(got, want)
        y = np.round(rng.normal(200.0, 400.0, n) * 4.0).astype(np.float32) / np.float32(4.0)   # ties, negatives
        seg = rng.integers(0, 12, n)
        o = np.lexsort((y, seg))
        ys, sg = _sorted_by_segment(seg, y)
        assert np.array_equal(ys, y[o]) and np.array_equal(sg, seg[o])
        flat = rng.integers(0, 40 * n, n)
        depth = rng.uniform(500.0, 4000.0, n)
        uniq, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
        nearest = np.full(uniq.size, np.inf)
        np.minimum.at(nearest, inv, depth)
        for n_cells in (40 * n, 10 ** 7):                  # the count per cell, and the sort for a huge grid
            c, d = _cell_counts(flat, depth, n_cells)
            assert np.array_equal(c, counts) and np.array_equal(d, nearest)
