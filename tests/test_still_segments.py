"""Still segments and the ground-truth-free metrics of ``palletd evaluate`` (issue 16, item 4).

The detection must find a vehicle standing still and nothing else: a simulated approach (3.2 → 1.2 m at 1 m/s,
then a 1 s dwell) comes out as one segment, the dwell, with and without its odometry, and its drive as none; a
simulated ``still`` recording as one segment of all its frames. The marking (``segments.jsonl``, frames.jsonl
``segment``) and ``--reference`` are read as docs/frames.md describes and refused with a message naming the file
where they are wrong, since a wrong marking would quietly report the spread of other frames.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from appliance.metrics import (
    STILL_BAND_MM,
    STILL_MIN_FRAMES,
    attach_references,
    detect_still,
    recording_metrics,
    repeatability,
)
from drivers.base import SourceError
from drivers.folder import FolderSource, read_segments

REPO = Path(__file__).resolve().parents[1]


def line(frame: int, x: float = 0.0, z: float = 2000.0, yaw: float = 0.0, accepted: bool = True,
         latency: float = 10.0) -> dict[str, Any]:
    pallet = {"x_mm": x, "y_mm": 500.0, "z_mm": z, "yaw_deg": yaw}
    return {"frame": frame, "found": accepted, "accepted": accepted, "pallet": pallet if accepted else None,
            "reason": "ok" if accepted else "no_pockets", "latency_ms": latency}


def test_a_pose_that_stays_in_the_band_is_one_segment_a_moving_one_none() -> None:
    still = [line(i, x=(-1) ** i * 3.0, yaw=0.1 * (i % 3)) for i in range(10)]
    assert detect_still(still) == [(0, 9)]
    # 1 m/s at 30 fps: 33 mm a frame, beyond the band from one frame to the next
    assert detect_still([line(i, z=3200.0 - 33.3 * i) for i in range(60)]) == []
    # a slow creep of 10 mm a frame (0.3 m/s at 30 fps): never 5 poses within 25 mm
    assert detect_still([line(i, z=3200.0 - 10.0 * i) for i in range(60)]) == []
    # turning on the spot at 9 deg/s (0.3 deg a frame): the yaw band ends it before 5 poses
    assert detect_still([line(i, yaw=0.3 * i) for i in range(30)]) == []


def test_a_creep_the_poses_cannot_tell_from_still_is_ended_by_odometry() -> None:
    """Under 6 mm a frame the pose band alone takes a creep for still; a recorded speed says otherwise."""
    creep = [line(i, z=2000.0 - 3.0 * i) for i in range(30)]
    assert detect_still(creep) != []
    assert detect_still(creep, moving=[True] * 30) == []


def test_short_groups_gaps_and_outliers() -> None:
    lines = [line(i) for i in range(STILL_MIN_FRAMES - 1)] + [line(10, x=500.0)]
    assert detect_still(lines) == []                     # 4 still poses are too few
    gap = [line(0), line(1), line(2, accepted=False), line(3, accepted=False), line(4), line(5), line(6)]
    assert detect_still(gap) == [(0, 6)]                 # two rejections in a row do not end it
    gap3 = [*gap[:4], line(3, accepted=False), *gap[4:]]
    assert detect_still(gap3) == []                      # three do
    jump = [line(i) for i in range(6)] + [line(6, x=STILL_BAND_MM + 1.0)] + [line(i) for i in range(7, 13)]
    assert detect_still(jump) == [(0, 5), (7, 12)]       # an outlier ends a segment, the next one starts after it


def test_segment_metrics_spread_and_reference_error() -> None:
    lines = [line(i, x=float(i), yaw=0.1 * i) for i in range(6)]
    rep = repeatability(lines, attach_references([], [{"segment": "hand", "first": 0, "last": 5,
                                                       "pose": {"x_mm": 0.0, "y_mm": 500.0, "z_mm": 2000.0,
                                                                "yaw_deg": 0.0}}]))
    (s,) = rep["segments"]
    assert s["source"] == "marked" and s["frames"] == 6 and s["accepted"] == 6
    assert s["spread"]["x_mm"]["range"] == 5.0 and s["spread"]["x_mm"]["std"] == pytest.approx(1.871, abs=1e-3)
    assert s["spread"]["yaw_deg"]["range"] == pytest.approx(0.5)
    assert s["error"]["position_mm"] == {"mean": 2.5, "max": 5.0}
    assert s["error"]["yaw_deg"]["max"] == pytest.approx(0.5)
    assert s["error"]["offset"]["x_mm"] == 2.5
    with pytest.raises(ValueError, match="names no marked segment"):
        attach_references([], [{"segment": "x", "first": None, "last": None, "pose": s["mean"]}])


def test_yaw_at_180_is_not_a_360_spread() -> None:
    lines = [line(i, yaw=179.9 if i % 2 else -179.9) for i in range(6)]
    assert detect_still(lines) == [(0, 5)]
    (s,) = repeatability(lines)["segments"]
    assert s["spread"]["yaw_deg"]["range"] == pytest.approx(0.2)


def test_recording_metrics_need_no_ground_truth() -> None:
    lines = [line(i, latency=float(i + 1)) for i in range(90)] + [line(90 + i, accepted=False) for i in range(10)]
    r = recording_metrics(lines)
    assert (r["frames"], r["found"], r["accepted"], r["found_rate"]) == (100, 90, 90, 0.9)
    assert r["reasons"] == {"no_pockets": 10, "ok": 90}
    assert r["not_accepted_frames"] == {"no_pockets": list(range(90, 100))}
    assert r["latency_ms"]["p99"] is not None and r["latency_ms"]["max"] == 90.0


def test_the_recording_table_lists_the_frames_each_reason_did_not_accept() -> None:
    """The frames to open next (``palletd inspect --frame N``): all of them in the JSON, the first 20 a reason in
    the table, the rest counted."""
    from appliance.commands.evaluate import recording_table
    lines = [line(i) for i in range(5)] + [line(5 + i, accepted=False) for i in range(25)]
    lines[2] = {**lines[2], "accepted": False, "reason": "low_quality"}
    m = {"recording": recording_metrics(lines), **repeatability(lines)}
    assert m["recording"]["not_accepted_frames"] == {"low_quality": [2], "no_pockets": list(range(5, 30))}
    text = recording_table(m)
    assert f"{'  low_quality in frames':30s} 2\n" in text
    assert f"{'  no_pockets in frames':30s} " + ", ".join(str(k) for k in range(5, 25)) + " and 5 more\n" in text


def test_marking_in_segments_jsonl_and_frames_jsonl(tmp_path: Path) -> None:
    from drivers.simulator import write_recording
    rec = tmp_path / "rec"
    write_recording("still", 6, 21, rec, noise=False)
    (rec / "segments.jsonl").write_text(json.dumps({"segment": "bay 1", "frames": [0, 2], "reference": {
        "x_mm": 1.0, "y_mm": 2.0, "z_mm": 3.0, "yaw_deg": 4.0}}) + "\n")
    stamps = [json.loads(s) for s in (rec / "frames.jsonl").read_text().splitlines()]
    for s in stamps[3:5]:
        s["segment"] = "bay 2"
    (rec / "frames.jsonl").write_text("".join(json.dumps(s) + "\n" for s in stamps))
    with FolderSource(rec) as src:
        assert [(s["segment"], s["first"], s["last"], s["frames"]) for s in src.segments] == [
            ("bay 1", 0, 2, None), ("bay 2", 3, 4, [3, 4])]
        assert src.segments[0]["reference"] == {"x_mm": 1.0, "y_mm": 2.0, "z_mm": 3.0, "yaw_deg": 4.0}
    for bad, msg in (('{"segment": "a", "frames": [3, 1]}', "first is after last"),
                     ('{"segment": "a", "frames": [1]}', r"\[first, last\]"),
                     ('{"segment": "a", "frames": [0, 1], "reference": {"x_mm": 1}}', "a pose must be"),
                     ('{"segment": "a", "frame": [0, 1]}', "expected"),
                     ('{"segment": "bay 2", "frames": [0, 1]}', "marked in both")):
        (rec / "segments.jsonl").write_text(bad + "\n")
        with pytest.raises(SourceError, match=msg):
            FolderSource(rec).open()
    (rec / "segments.jsonl").write_text('{"segment": "a", "frames": [0, 1]}\n{"segment": "a", "frames": [2, 3]}\n')
    with pytest.raises(SourceError, match="named twice"):
        read_segments(rec / "segments.jsonl")


def _evaluate(rec: Path, *extra: str) -> dict[str, Any]:
    proc = subprocess.run([sys.executable, "-m", "appliance.cli", "evaluate", str(rec), "--json", *extra],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout)


@pytest.fixture(scope="module")
def approach(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """72 frames of the simulated approach: driving (1 m/s, odometry 1000 mm/s) to frame 60, then standing."""
    from drivers.simulator import write_recording
    rec = tmp_path_factory.mktemp("approach") / "approach"
    write_recording("approach", 72, 32, rec)
    return rec


@pytest.mark.parametrize("extra", [(), ("--no-odometry",)])
def test_a_simulated_approach_is_not_split_into_still_segments(approach: Path, extra: tuple[str, ...]) -> None:
    m = _evaluate(approach, *extra)
    segs = [(s["segment"], s["source"], s["accepted"]) for s in m["segments"]]
    assert segs == [("still 60-71", "detected", 12)], segs      # the dwell at 1.2 m, and nothing of the drive
    assert m["still_detection"]["odometry"] is (not extra)
    assert m["ground_truth"] is True and m["recording"]["frames"] == 72 and m["position_error_mm"]["p95"] is not None


def test_a_simulated_still_recording_is_one_segment(tmp_path: Path) -> None:
    from drivers.simulator import write_recording
    rec = tmp_path / "still"
    write_recording("still", 12, 31, rec)
    m = _evaluate(rec)
    assert [(s["first"], s["last"], s["accepted"]) for s in m["segments"]] == [(0, 11, 12)]
    sp = m["segments"][0]["spread"]
    assert max(sp[k]["range"] for k in ("x_mm", "y_mm", "z_mm")) < 5.0 and sp["yaw_deg"]["range"] < 0.3


def test_evaluate_without_ground_truth_prints_the_recording_table(tmp_path: Path) -> None:
    """No groundtruth.jsonl: no error rows and no 'accepts on empty frames', the rates, latency and segments."""
    from drivers.simulator import write_recording
    rec = tmp_path / "still"
    write_recording("still", 6, 31, rec)
    (rec / "groundtruth.jsonl").unlink()
    ref = tmp_path / "ref.jsonl"
    ref.write_text(json.dumps({"segment": "all", "frames": [0, 5], "x_mm": 0.0, "y_mm": 0.0, "z_mm": 2000.0,
                               "yaw_deg": 0.0}) + "\n")
    m = _evaluate(rec, "--reference", str(ref))
    assert m["ground_truth"] is False and "accepts_on_empty" not in m and "found_rate" not in m
    assert m["recording"]["accepted"] == 6 and [s["segment"] for s in m["segments"]] == ["all"]
    assert m["segments"][0]["error"]["position_mm"]["max"] > 0
    text = subprocess.run([sys.executable, "-m", "appliance.cli", "evaluate", str(rec)], cwd=REPO,
                          capture_output=True, text=True, timeout=300, check=True).stdout
    assert "accepted                       6 (100.0%)" in text and "p99" in text and "| still 0-5 | detected |" in text
    assert "accepts on empty" not in text and "position error" not in text


def test_a_bad_reference_file_is_refused_with_its_name(tmp_path: Path) -> None:
    from drivers.simulator import write_recording
    rec = tmp_path / "still"
    write_recording("still", 2, 31, rec, noise=False)
    for text, msg in (('{"segment": "x", "x_mm": 1, "y_mm": 2, "z_mm": 3, "yaw_deg": 4}', "names no marked segment"),
                      ('{"segment": "x", "frames": [0, 1], "x_mm": 1}', "a pose must be"),
                      ('{"segment": "x", "frames": [0, 1], "x_mm": 1, "y_mm": 2, "z_mm": 3, "yaw": 4}', "unknown key"),
                      ("not json", "neither JSON")):
        ref = tmp_path / "ref.jsonl"
        ref.write_text(text + "\n")
        proc = subprocess.run([sys.executable, "-m", "appliance.cli", "evaluate", str(rec), "--reference", str(ref)],
                              cwd=REPO, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 1 and msg in proc.stderr, proc.stderr


def test_replay_mode_reads_the_folder_marking(tmp_path: Path) -> None:
    """``--replay`` scores a replay file with the recording folder's marking (and no odometry: poses decide)."""
    golden = REPO / "tests" / "golden" / "still.jsonl"
    from drivers.simulator import write_recording
    rec = tmp_path / "still"
    write_recording("still", 2, 31, rec, noise=False)
    (rec / "groundtruth.jsonl").unlink()      # its 2 frames' truth would not be the golden file's 12
    (rec / "segments.jsonl").write_text('{"segment": "first half", "frames": [0, 5]}\n')
    shutil.copy(golden, tmp_path / "replay.jsonl")
    m = _evaluate(rec, "--replay", str(tmp_path / "replay.jsonl"))
    assert m["ground_truth"] is False
    segs = [(s["segment"], s["source"]) for s in m["segments"]]
    assert segs == [("first half", "marked"), ("still 6-11", "detected")]
