"""Every real recording in ``../shared/data`` through ``palletd evaluate --json`` (the real CLI, in a subprocess),
its numbers held as regressions.

Real recordings have no ground truth, so what is held is what ``evaluate`` measures without it: found and
accepted counts may not fall, and the spread (max − min and std) of x, y, z and yaw over each still segment may
not grow by more than a small margin. The latency p99 is printed (``pytest -s``) but not asserted: timing on a
shared test machine is noise, speed is checked by the benchmarks only.

Each recording folder needs an entry in :data:`EXPECTED` and its config in ``tests/data/real/NAME.toml`` (a
sensor, pallet type and mount the defaults do not describe); a new folder without them fails with a message
saying what to add, rather than being skipped, so that a recording dropped into ``../shared/data`` gets scored.
The recordings live in ``../shared`` and never ship with the product: without it the tests skip and say so.

Today's numbers (docs/accuracy-real.md has the table and how they were measured):

real-tof-plastic-pallet (ifm O3D303, 59 frames, config tests/data/real/real-tof-plastic-pallet.toml):
found 57, accepted 57 (no_pockets 2, ok 57: the 10 frames at 17-23° that max_yaw_deg = 15 rejected as yaw_limit are
accepted since session 10; frame 48, its tub holding most of the solid, since the front view also searches the
solids' feet; frames 40, 45 and 56, the pallet turned 33-38°, since session 15: the front view's planes turned
beyond search_yaw_deg = 25° up to max_yaw_deg = 45° find them, searched in a frame that found nothing else;
frames 44 and 55, their faces cut by the image's edge, since session 16: scored over the template's part in
view; the 2 left are corner views); still
segments detected: frames 10-15 and 20-27 (the README's two groups; nothing else holds 5 poses in the 25 mm / 1°
box); spread max − min / std, x y z mm, yaw °:
10-15 (6 accepted): 2.51 / 0.908, 1.78 / 0.630, 2.64 / 1.019, 0.19 / 0.064;
20-27 (8 accepted): 0.88 / 0.301, 1.78 / 0.654, 2.51 / 0.813, 0.20 / 0.073 (0.88 / 0.328, 1.78 / 0.684,
2.51 / 0.807, 0.18 / 0.069 before the tracker weighed each frame's yaw by its σ: the tracked seeds move the replay).
10-15 spread 12.33 mm sideways and 8.33 mm in height while the face alignment took the plain minimum of its miss
count (at 16 mm a pixel, one pixel fewer misses than a plateau 18 mm wide); it now moves the pose only as far as
the nearest shift within two misses of the fewest (docs/tuning.md, "Face alignment: ties go to the pose it had").
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
CONFIGS = REPO / "tests" / "data" / "real"

#: the spread of a segment may grow by this much before the test fails (range, std): a few tenths of the ToF's
#: 16 mm pixel, so that an estimator change that moves a pose by a fraction of a pixel passes and one that
#: loosens the face alignment does not
RANGE_MARGIN_MM, STD_MARGIN_MM = 2.0, 1.0
RANGE_MARGIN_DEG, STD_MARGIN_DEG = 0.1, 0.05

#: today's numbers per recording folder: frames, found and accepted (floors), the detected still segments by
#: name with their spread per axis as (max − min, std) (ceilings, + the margins above)
EXPECTED: dict[str, dict[str, Any]] = {
    "real-tof-plastic-pallet": {
        "frames": 59, "found": 57, "accepted": 57,
        "segments": {
            "still 10-15": {"frames": 6, "accepted": 6, "x_mm": (2.51, 0.908), "y_mm": (1.78, 0.63),
                            "z_mm": (2.64, 1.019), "yaw_deg": (0.19, 0.064)},
            "still 20-27": {"frames": 8, "accepted": 8, "x_mm": (0.88, 0.301), "y_mm": (1.78, 0.654),
                            "z_mm": (2.51, 0.813), "yaw_deg": (0.2, 0.073)},
        },
    },
}


def _recordings() -> list[str | None]:
    if not SHARED_DATA.is_dir():
        return [None]
    return sorted(p.name for p in SHARED_DATA.iterdir() if p.is_dir())


def _folder(name: str | None) -> Path:
    if name is None:
        pytest.skip(f"real recordings not available: {SHARED_DATA} is absent (they live in ../shared, never in "
                    "the product)")
    return SHARED_DATA / name


def evaluate(rec: Path, *extra: str) -> dict[str, Any]:
    """``palletd evaluate REC --config tests/data/real/NAME.toml --json ...`` in a subprocess, its JSON."""
    config = CONFIGS / f"{rec.name}.toml"
    proc = subprocess.run([sys.executable, "-m", "appliance.cli", "evaluate", str(rec), "--config", str(config),
                           "--json", *extra], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout)


_RUNS: dict[str, dict[str, Any]] = {}


def _plain_run(rec: Path) -> dict[str, Any]:
    """One plain evaluation per recording for the whole module (a real recording takes seconds)."""
    if rec.name not in _RUNS:
        _RUNS[rec.name] = evaluate(rec)
    return _RUNS[rec.name]


@pytest.mark.parametrize("name", _recordings())
def test_every_real_recording_has_a_config_and_expected_numbers(name: str | None) -> None:
    rec = _folder(name)
    missing = [what for what, ok in (("an EXPECTED entry in tests/test_real_recordings.py", rec.name in EXPECTED),
                                     (f"its config {CONFIGS / (rec.name + '.toml')}",
                                      (CONFIGS / f"{rec.name}.toml").is_file())) if not ok]
    assert not missing, (f"new real recording {rec}: add {' and '.join(missing)} (run `palletd evaluate {rec} "
                         "--config ... --json` and write today's numbers down, here and in docs/accuracy-real.md)")


@pytest.mark.parametrize("name", _recordings())
def test_real_recording_holds_todays_numbers(name: str | None) -> None:
    rec = _folder(name)
    if rec.name not in EXPECTED or not (CONFIGS / f"{rec.name}.toml").is_file():
        pytest.fail(f"{rec}: no EXPECTED entry or config (see test_every_real_recording_has_a_config_...)")
    want = EXPECTED[rec.name]
    m = _plain_run(rec)
    r = m["recording"]
    print(f"\n{rec.name}: found {r['found']}/{r['frames']}, accepted {r['accepted']}, latency p99 "
          f"{r['latency_ms']['p99']} ms (recorded, not asserted), reasons {r['reasons']}")
    assert m["ground_truth"] is False and "position_error_mm" not in m   # no fake ground-truth rows
    assert r["frames"] == want["frames"]
    assert r["found"] >= want["found"], f"found {r['found']} < today's {want['found']}"
    assert r["accepted"] >= want["accepted"], f"accepted {r['accepted']} < today's {want['accepted']}"
    assert "internal_error" not in r["reasons"] and "frame_error" not in r["reasons"]
    assert r["latency_ms"]["p99"] is not None
    got = {s["segment"]: s for s in m["segments"]}
    for seg, w in want["segments"].items():
        assert seg in got, f"still segment {seg} not detected any more; detected: {sorted(got)}"
        s = got[seg]
        assert s["source"] == "detected" and s["frames"] == w["frames"] and s["accepted"] >= w["accepted"]
        for axis in ("x_mm", "y_mm", "z_mm", "yaw_deg"):
            rng, std = w[axis]
            mr, ms = (RANGE_MARGIN_DEG, STD_MARGIN_DEG) if axis == "yaw_deg" else (RANGE_MARGIN_MM, STD_MARGIN_MM)
            sp = s["spread"][axis]
            assert sp["range"] <= rng + mr, f"{seg} {axis}: spread {sp['range']} > today's {rng} + {mr}"
            assert sp["std"] <= std + ms, f"{seg} {axis}: std {sp['std']} > today's {std} + {ms}"


def test_tof_marked_segments_and_reference(real_tof_recording: Path, tmp_path: Path) -> None:
    """The ToF recording (read-only) marked from outside: ``--segments`` names 10-15 and the 4-frame group 16-19
    (same place, a changed picture; too short for detection), ``--reference`` gives 10-15 a pose by name and
    adds 20-27 by its frames. Marked segments are reported as given and nothing else is detected among them."""
    seg = tmp_path / "segments.jsonl"
    seg.write_text('{"segment": "A", "frames": [10, 15]}\n{"segment": "B", "frames": [16, 19]}\n')
    ref = tmp_path / "reference.json"
    ref.write_text(json.dumps([
        {"segment": "A", "x_mm": 283.0, "y_mm": 500.0, "z_mm": 2697.0, "yaw_deg": 0.0},
        {"segment": "C", "frames": [20, 27], "x_mm": 82.0, "y_mm": 487.0, "z_mm": 2746.0, "yaw_deg": 4.0}]))
    m = evaluate(real_tof_recording, "--segments", str(seg), "--reference", str(ref))
    got = {s["segment"]: s for s in m["segments"]}
    assert sorted(got) == ["A", "B", "C"] and {s["source"] for s in got.values()} == {"marked"}
    plain = {s["segment"]: s for s in _plain_run(real_tof_recording)["segments"]}
    if "still 10-15" in plain:
        assert got["A"]["spread"] == plain["still 10-15"]["spread"]
    assert got["B"]["frames"] == 4 and got["B"]["error"] is None
    for name in ("A", "C"):
        e = got[name]["error"]
        assert e is not None and e["position_mm"]["mean"] <= e["position_mm"]["max"] < 30.0
        assert e["yaw_deg"]["max"] < 0.5
    assert got["C"]["error"]["offset"]["x_mm"] == pytest.approx(got["C"]["mean"]["x_mm"] - 82.0, abs=1e-2)
