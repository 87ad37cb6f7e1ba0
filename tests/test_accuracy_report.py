"""``make accuracy`` smoke test: the short mode simulates, replays and scores every scenario; the target check
flags what misses; a short run is never rendered into docs."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import pytest

from appliance.pallet_types import BUILTIN
from appliance.settings import MIXED_TYPES
from benchmarks import accuracy

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def short_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, dict, Path]:
    out = tmp_path_factory.mktemp("accuracy") / "accuracy.json"
    proc = subprocess.run([sys.executable, "-m", "benchmarks.accuracy", "--short", "--jobs", "2", "--json", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout, json.loads(out.read_text()), out


def test_every_scenario_is_scored(short_run: tuple[str, dict, Path]) -> None:
    text, result, _ = short_run
    assert accuracy.TARGETS_LINE in text
    names = [r["scenario"] for r in result["results"]]
    assert names == [s for s, _ in accuracy.SCENARIOS + accuracy.WAREHOUSE_SCENARIOS + accuracy.CATALOGUE_SCENARIOS
                     + accuracy.PUTAWAY_SCENARIOS]
    assert [r["group"] for r in result["results"]] == ["standard"] * len(accuracy.SCENARIOS) + \
        ["warehouse"] * len(accuracy.WAREHOUSE_SCENARIOS) + ["catalogue"] * len(accuracy.CATALOGUE_SCENARIOS) + \
        ["putaway"] * len(accuracy.PUTAWAY_SCENARIOS)
    assert accuracy.WAREHOUSE_TARGETS_LINE in text and accuracy.CATALOGUE_TARGETS_LINE in text
    assert accuracy.PUTAWAY_TARGETS_LINE in text
    # every built-in type is measured alone, with that type configured first (the mixed types after it), and
    # the mixed scenario with all its types (issue 19), each row with its type-right rate
    catalogue = [r for r in result["results"] if r["group"] == "catalogue" and r["scenario"] != "mixed"]
    assert sorted(r["pallet_type"] for r in catalogue) == sorted(BUILTIN)
    assert all(r["scenario"] == f"type-{r['pallet_type']}" for r in catalogue)
    assert all(r["types"][0] == r["pallet_type"] and set(MIXED_TYPES) <= set(r["types"]) for r in catalogue)
    mixed = next(r for r in result["results"] if r["scenario"] == "mixed")
    assert mixed["group"] == "catalogue" and mixed["types"] == list(MIXED_TYPES)
    assert "type right (of accepted)" in text and "type_right_rate" in mixed["metrics"]
    for r in result["results"]:
        m = r["metrics"]
        if r["group"] == "putaway":
            bay = r["scenario"].startswith("bay")
            assert m["rack"]["frames_with_bay"] == (r["frames"] if bay else 0), r["scenario"]
            assert m["volume"]["frames"] == (r["frames"] if bay else 0)
            continue
        want = r["frames"] if r["scenario"] != "empty" else 0
        assert m["frames"] == r["frames"] and m["frames_with_pallet"] == want, r["scenario"]
        assert f"| {r['scenario']}" in text
    assert next(r for r in result["results"] if r["scenario"] == "long")["pallet_type"] == "epal-long"
    assert next(r for r in result["results"] if r["scenario"] == "still")["frames"] == 3 * accuracy.STILL_FACTOR


def test_the_target_check_flags_misses(short_run: tuple[str, dict, Path]) -> None:
    _, result, _ = short_run
    floor = next(r for r in result["results"] if r["scenario"] == "floor")
    bad = copy.deepcopy(floor["metrics"])
    bad["yaw_error_deg"]["p95"] = 0.51
    bad["accepted_rate"] = 0.96
    bad["false_accepts"] = 1
    assert accuracy._misses(bad) == ["accepted", "yaw", "false accepts"]
    empty = copy.deepcopy(next(r for r in result["results"] if r["scenario"] == "empty")["metrics"])
    empty["accepts_on_empty"] = 2
    assert accuracy._misses(empty) == ["accepts_on_empty"]
    assert "| ✗ accepted, yaw, false accepts |" in accuracy.table({"results": [{**floor, "metrics": bad}]})


def test_a_short_run_is_not_rendered(short_run: tuple[str, dict, Path], tmp_path: Path) -> None:
    _, _, path = short_run
    proc = subprocess.run([sys.executable, "-m", "benchmarks.accuracy", "--render", str(tmp_path / "a.md"),
                           "--from", str(path)], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0 and "smoke run" in proc.stderr
    assert not (tmp_path / "a.md").exists()


def test_a_full_run_renders_from_its_json(short_run: tuple[str, dict, Path], tmp_path: Path) -> None:
    _, result, _ = short_run
    full = {**result, "settings": {**result["settings"], "short": False}}
    src = tmp_path / "full.json"
    src.write_text(json.dumps(full))
    md = tmp_path / "accuracy.md"
    assert accuracy.main(["--render", str(md), "--from", str(src)]) == 0
    text = md.read_text()
    assert text.startswith("# Accuracy on simulator scenarios")
    assert accuracy.table(full) in text and "make accuracy" in text
