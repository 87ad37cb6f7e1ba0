"""``make bench`` smoke test: the short mode runs, prints the tables and writes the JSON (timings never asserted)."""

from __future__ import annotations

import copy
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from appliance.geometry import Mount, d415_intrinsics, deproject_pixels
from benchmarks import baselines, bench_pipeline, render
from drivers.base import Frame

REPO = Path(__file__).resolve().parents[1]
RESOLUTIONS = ("848x480", "1280x720")


@pytest.fixture(scope="module")
def short_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, dict]:
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    proc = subprocess.run([sys.executable, "-m", "benchmarks", "--short", "--json", str(out)], cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout, json.loads(out.read_text())


def test_short_run_prints_the_tables(short_run: tuple[str, dict]) -> None:
    text, _ = short_run
    assert "SHORT smoke run" in text
    assert bench_pipeline.TARGETS_LINE in text
    assert "| stage (thesis Table 4.4) | thesis mean |" in text
    for stage in (*bench_pipeline.TABLE_STAGES, "ICP only: full-frame kiss-icp", "ICP only: Open3D point-to-point",
                  "Total + PNG decode", "Total + .db3 playback fetch"):
        assert f"| {stage}" in text, stage
    for res in ("848×480", "1280×720"):
        assert f"Time per stage at {res}" in text
    assert "| target | measured | met? |" in text
    assert "CPU share of one core at 30 fps" in text


def test_short_run_json_has_every_number(short_run: tuple[str, dict]) -> None:
    _, result = short_run
    assert result["short"] is True
    for key in ("date", "platform", "cpu_model", "python", "numpy", "opencv", "kiss_icp"):
        assert result["machine"][key], key
    assert result["settings"]["frames_per_config"] == bench_pipeline.SHORT["frames"]
    assert set(result["resolutions"]) == set(RESOLUTIONS)
    for r in result["resolutions"].values():
        assert set(r["scenarios"]) == set(bench_pipeline.SCENARIOS)
        assert r["status"]["palletd"] == "ok" and r["status"]["kiss_full_frame"] == "ok"
        for group in (*r["scenarios"].values(), r["all"]):
            p = group["palletd"]
            assert set(bench_pipeline.STAGES) <= set(p["stages"])
            for s in (*p["stages"].values(), p["total"], p["total_with_png"]):
                assert {"mean", "median", "p99"} <= set(s) and s["mean"] is not None
            assert {"position_p95_mm", "yaw_p95_deg"} <= set(p["accuracy"])
        assert r["peak_rss_mb"]["palletd"] > 0
        assert r["realtime"]["cpu_share"] > 0.0 and r["realtime"]["frames"] > 0
    names = [t["target"] for t in result["targets_result"]]
    assert len(names) == 6 and all(t["met"] in (True, False, None) for t in result["targets_result"])


def test_ratios_are_baseline_over_palletd_on_the_same_frames(short_run: tuple[str, dict]) -> None:
    _, result = short_run
    for r in result["resolutions"].values():
        for mode in ("kiss_full_frame", "open3d"):
            if r["status"][mode] != "ok":
                assert mode == "open3d" and r["status"][mode] == "not installed"
                continue
            rows = r["per_frame"][mode]
            pal = r["per_frame"]["palletd"]
            ran = [(sc, i) for sc, v in rows.items() for i, row in enumerate(v) if "total_ms" in row]
            assert ran, mode
            want = np.mean([rows[sc][i]["total_ms"] for sc, i in ran]) / np.mean([pal[sc][i]["total_ms"]
                                                                                    for sc, i in ran])
            assert r["all"][mode]["ratio_mean"] == pytest.approx(want)
            assert r["all"][mode]["ratio_mean"] > 0


def test_render_writes_the_performance_page(short_run: tuple[str, dict], tmp_path: Path) -> None:
    _, result = short_run
    src = tmp_path / "bench.json"
    src.write_text(json.dumps(result))
    out = tmp_path / "performance.md"
    assert render.main([str(out), "--from", str(src)]) == 0
    text = out.read_text()
    assert text.startswith("# Performance")
    assert "make bench BENCH_ARGS=--short" in text and "python -m benchmarks.render" in text
    assert result["machine"]["cpu_model"] in text
    assert render.tables(result, heading=False) in text


def test_without_open3d_the_columns_say_not_installed(short_run: tuple[str, dict]) -> None:
    _, result = short_run
    r2 = copy.deepcopy(result)
    for r in r2["resolutions"].values():
        r["status"]["open3d"] = "not installed"
        r["peak_rss_mb"]["open3d"] = None
        for group in (*r["scenarios"].values(), r["all"]):
            group.pop("open3d", None)
    r2["targets_result"] = bench_pipeline.judge(r2)
    text = render.tables(r2)
    assert "not installed" in text
    assert "| not measured |" in text
    assert [t["met"] for t in r2["targets_result"] if "Open3D" in t["target"]] == [None, None]


def test_open3d_missing_is_reported_not_raised(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import cv2

    monkeypatch.setitem(sys.modules, "open3d", None)  # import open3d now raises ImportError
    assert baselines.open3d_version() is None
    threads = cv2.getNumThreads()
    try:
        out = bench_pipeline.worker("open3d", tmp_path, "848x480", 0.0)
    finally:
        cv2.setNumThreads(threads)  # the worker sets one thread, as its own process would
    assert out["status"] == "not installed"


def test_full_cloud_is_every_measured_pixel() -> None:
    intr = d415_intrinsics(848, 480)
    depth = np.zeros((480, 848), np.uint16)
    depth[100:110, 200:220] = 1500
    depth[300, 400] = 2500
    frame = Frame(depth, 0.001, intr, 0.0, 0)
    cloud = baselines.full_cloud(frame, Mount(600.0, 0.0, 0.0))
    v, u = np.nonzero(depth)
    assert cloud.shape == (201, 3)
    np.testing.assert_allclose(cloud, deproject_pixels(intr, u, v, depth[v, u].astype(float)), atol=1e-9)


def test_a_stage_palletd_adds_gets_its_own_row() -> None:
    rows = [{"stages_ms": {"ICP": 1.0, "Front view match": 2.0}}, {"stages_ms": {"ICP": 1.0}}]
    assert bench_pipeline.stage_names(rows) == [*bench_pipeline.STAGES, "Front view match"]


def test_a_pose_on_a_neighbour_is_a_selection_miss_not_an_accuracy_error() -> None:
    target = {"x_mm": 0.0, "y_mm": 50.0, "z_mm": 2000.0, "yaw_deg": 2.0}
    neighbour = {"x_mm": 900.0, "y_mm": 50.0, "z_mm": 2010.0, "yaw_deg": 1.0}
    near = dict(target, x_mm=4.0)
    on_neighbour = dict(neighbour, x_mm=903.0)
    nowhere = dict(target, x_mm=400.0)
    assert bench_pipeline._errors(near, target, [neighbour])[2] == 0
    assert bench_pipeline._errors(on_neighbour, target, [neighbour])[2] == 1
    assert bench_pipeline._errors(nowhere, target, [neighbour])[2] == 0      # a false accept stays an error
    acc = bench_pipeline._accuracy([bench_pipeline._errors(p, target, [neighbour])
                                    for p in (near, on_neighbour, near, None)])
    assert acc["n"] == 2 and acc["other_pallet_chosen"] == 1 and acc["position_p95_mm"] == pytest.approx(4.0)
    assert "(1 other)" in render._acc(acc)


def test_short_run_has_the_live_loop_full_and_tracking(short_run: tuple[str, dict]) -> None:
    text, result = short_run
    live = result["live_loop"]
    assert set(live["drives"]) == {"approach", "rack-approach"} and live["frames"] >= 3
    for drive in live["drives"].values():
        for name in ("full", "tracking"):
            t = drive[name]["time_ms"]
            assert t["median"] > 0 and t["p99"] >= t["median"]
        assert drive["full"]["full_search_every"] == 0 and drive["tracking"]["full_search_every"] > 0
    assert "### Live loop on a continuous drive" in text


def test_the_baselines_front_end_stops_at_the_rough_pose() -> None:
    """A baseline starts from palletd's rough pose: its time counts palletd's stages up to it (fallbacks
    included), never the refinement or the finishing steps after it, which the baseline does not run."""
    from types import SimpleNamespace

    stages = {"Level": 1.0, "Rectangle detection": 2.0, "Pocket / face best fit": 3.0, "Front view match": 4.0,
              "Rough pose estimation": 5.0, "Cropping": 100.0, "PCD conversion": 100.0, "Face plane fit": 100.0,
              "ICP": 100.0, "Quality": 100.0, "Face alignment": 100.0, "Side face yaw": 100.0}
    assert baselines.front_ms(SimpleNamespace(timings_ms=stages)) == pytest.approx(15.0)


def test_full_runs_add_the_warehouse_scenarios_and_short_runs_do_not(short_run: tuple[str, dict]) -> None:
    from appliance.settings import WAREHOUSE_SCENARIOS

    text, result = short_run
    assert set(bench_pipeline.FULL_SCENARIOS) == {*bench_pipeline.SCENARIOS, *WAREHOUSE_SCENARIOS}
    assert not set(result["settings"]["scenarios"]) & set(WAREHOUSE_SCENARIOS)
    assert "palletd ms mean / median / p99 / max | CPU ms p99 / max |" in text
    for r in result["resolutions"].values():
        assert all(g["palletd"]["total"]["max"] is not None for g in r["scenarios"].values())


def test_frame_budget_benchmark_prints_the_worst_case_per_scenario(tmp_path: Path, capsys) -> None:
    from benchmarks import frame_budget

    out = tmp_path / "fb.json"
    assert frame_budget.main(["--frames", "2", "--scenario", "empty", "--noise", "d415", "--no-tof",
                              "--cache", str(tmp_path), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| p99 ms | max ms |" in text and "| empty | d415 | 33 ms | 2 |" in text
    s = json.loads(out.read_text())["summary"][0]
    assert {"p99", "max", "over", "cut", "worst_stage"} <= set(s) and s["n"] == 2


def test_replay_identity_compare_names_what_moved(tmp_path, capsys) -> None:
    """benchmarks.replay_identity's compare: identical files pass, a moved candidate fails and is named."""
    import json

    from benchmarks.replay_identity import compare
    line = {"rec": "floor-150", "frame": 3, "all_candidates": [{"pose": ["0x1.0p+0"]}]}
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    a.write_text(json.dumps(line) + "\n")
    b.write_text(json.dumps(line) + "\n")
    assert compare(a, b) == 0 and "IDENTICAL" in capsys.readouterr().out
    b.write_text(json.dumps({**line, "all_candidates": [{"pose": ["0x1.0000000000001p+0"]}]}) + "\n")
    assert compare(a, b) == 1
    out = capsys.readouterr().out
    assert "floor-150 frame 3" in out and "all_candidates" in out


def test_the_type_benchmark_prints_the_ratio(capsys) -> None:
    from benchmarks import bench_types

    assert bench_types.main(["--short", "--scenario", "floor"]) == 0
    text = capsys.readouterr().out
    assert "| scenario | frames | one type ms/frame | 3 types ms/frame | ratio |" in text
    assert "| floor | 2 |" in text and "**all but mixed**" in text and "| mixed | 2 |" in text
    assert math.isfinite(float(text.split("**all but mixed**")[1].split("**")[1].rstrip("×")))
