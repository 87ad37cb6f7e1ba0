"""``palletd teach-pallet``: a type measured from simulated EPAL frames matches EN 13698-1, bad input is refused
with its exit code, an existing config is not changed silently."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from appliance.commands.teach_pallet import parse_frames, redetect, toml_table, with_table
from appliance.config import load_config, resolve_pallet_type
from appliance.pallet_types import epal, epal_long
from appliance.replay import open_source
from drivers.base import FrameError
from drivers.simulator import write_recording

ROOT = Path(__file__).resolve().parents[1]


def teach(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "appliance.cli", "teach-pallet", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


def _standard(ptype) -> dict:
    half = ptype.face_width_mm / 2.0
    blocks = sorted({(b.lo[0] + half, b.hi[0] + half) for b in ptype.boxes if b.part == "block"})
    return {"face_width_mm": ptype.face_width_mm, "height_mm": ptype.height_mm, "block_x_mm": blocks,
            "pocket_height_mm": ptype.pocket_height_mm, "pocket_bottom_mm": ptype.pocket_bottom_mm}


def _assert_close(taught, standard: dict, tol: float) -> None:
    for key in ("face_width_mm", "height_mm", "pocket_height_mm", "pocket_bottom_mm"):
        assert abs(getattr(taught, key) - standard[key]) <= tol, (key, getattr(taught, key), standard[key])
    half = taught.face_width_mm / 2.0
    blocks = [(b.lo[0] + half, b.hi[0] + half) for b in taught.boxes if b.part == "block"]
    assert len(blocks) == len(standard["block_x_mm"])
    for got, want in zip(blocks, standard["block_x_mm"], strict=True):
        assert abs(got[0] - want[0]) <= tol and abs(got[1] - want[1]) <= tol, (blocks, standard["block_x_mm"])


@pytest.mark.parametrize("scenario, ptype, noise, growth", [
    ("teach", epal(), "d415", "0"), ("teach-long", epal_long(), "d415", "0"),
    ("teach", epal(), "d415-real", "2"), ("teach-long", epal_long(), "d415-real", "2")])
def test_taught_from_simulated_epal_within_10_mm(tmp_path: Path, scenario: str, ptype, noise: str,
                                                 growth: str) -> None:
    rec = tmp_path / "rec"
    write_recording(scenario, 6, 3, rec, noise=noise)
    out = tmp_path / "taught.toml"
    r = teach(str(rec), "--name", "taught", "--write", str(out), "--compare-type", ptype.name,
              "--edge-growth-px", growth)
    assert r.returncode == 0, r.stderr
    taught = resolve_pallet_type(load_config(out).pallet.__class__(type="taught",
                                                                   custom=load_config(out).pallet.custom))
    _assert_close(taught, _standard(ptype), 10.0)
    assert "taught: found 6/6, accepted 6/6" in r.stderr, r.stderr


def test_nothing_to_teach_is_exit_3_with_the_reason(tmp_path: Path) -> None:
    rec = tmp_path / "empty"
    write_recording("empty", 2, 1, rec)                 # a hall or an empty rack: no pallet face
    r = teach(str(rec), "--name", "x")
    assert r.returncode == 3, r.stderr
    assert "nothing to teach" in r.stderr and r.stdout == ""


def test_bad_arguments_are_exit_2(tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    write_recording("teach", 2, 1, rec)
    assert teach(str(rec), "--name", "x", "--frames", "5:2").returncode == 2
    assert teach(str(rec), "--name", "epal").returncode == 2            # a built-in name
    assert teach(str(rec), "--name", "a b").returncode == 2
    assert teach(str(rec), "--name", "x", "--frames", "10:").returncode == 2   # no frames there
    assert teach(str(tmp_path / "nope"), "--name", "x").returncode == 2


def test_an_existing_config_changes_only_with_force(tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    write_recording("teach", 3, 2, rec)
    cfg = tmp_path / "palletd.toml"
    cfg.write_text('[pallet]\ntype = "epal"\n')
    r = teach(str(rec), "--name", "mine", "--write", str(cfg))
    assert r.returncode == 2 and "--force" in r.stderr and "+[pallet.custom.mine]" in r.stderr
    assert cfg.read_text() == '[pallet]\ntype = "epal"\n'
    r = teach(str(rec), "--name", "mine", "--write", str(cfg), "--force")
    assert r.returncode == 0, r.stderr
    settings = load_config(cfg)
    assert settings.pallet.type == "epal" and "mine" in settings.pallet.custom


def test_frames_and_table_helpers() -> None:
    assert parse_frames(":") == (None, None) and parse_frames("3:9") == (3, 9) and parse_frames("4:") == (4, None)
    with pytest.raises(ValueError):
        parse_frames("3-9")
    table = toml_table("t", {"face_width_mm": 800, "height_mm": 144, "length_mm": 1200,
                             "block_x_mm": [[0, 100], [350, 450], [700, 800]], "pocket_height_mm": 100,
                             "pocket_bottom_mm": 0})
    old = '[pallet]\ntype = "t"\n\n[pallet.custom.t]\nface_width_mm = 1\n\n[estimator]\nmax_range_mm = 5000\n'
    new = with_table(old, "t", table)
    assert new.count("[pallet.custom.t]") == 1 and "face_width_mm = 800" in new and "[estimator]" in new


def _teach_tof(recording: Path, tmp_path: Path) -> tuple[subprocess.CompletedProcess, object]:
    """``palletd teach-pallet`` on frames 10-15 of the ToF recording: its one still group square to the camera
    (yaw 0.2°, 2.63 m, 16.4 mm/px, a tub on the deck); the command's result and the taught type."""
    out = tmp_path / "taught.toml"
    r = teach(str(recording), "--frames", "10:16", "--name", "taught", "--write", str(out),
              "--config", str(ROOT / "tests/data/real/real-tof-plastic-pallet.toml"))
    assert r.returncode == 0, r.stderr
    custom = load_config(out).pallet.custom
    return r, resolve_pallet_type(load_config(out).pallet.__class__(type="taught", custom=custom))


@pytest.mark.xfail(strict=True, reason="not met at 16.4 mm a pixel (2.63 m): frames 10-15 give "
                   "width 980.5 (-19.5), first block 0-84 (-16 on its inner edge), pocket height 141 (+16); the "
                   "rest within 7.5 mm. Stable over 12 floor levellings of that camera position (worst error "
                   "16-22 mm), no levelling moves it in; the ends lie in ToF mixed pixels (the face share "
                   "read from them moves each end by up to 0.5 px with the mixing model) and the floor under the "
                   "face is known to ~8 mm (the level floor bows 45 mm over 1.2 m there). docs/tuning.md, "
                   "'teach-pallet on the real ToF recording'")
def test_taught_from_the_real_tof_recording_within_15_mm(real_tof_recording: Path, tmp_path: Path) -> None:
    _, taught = _teach_tof(real_tof_recording, tmp_path)
    readme = {"face_width_mm": 1000.0, "height_mm": 150.0, "block_x_mm": [(0, 100), (440, 560), (900, 1000)],
              "pocket_height_mm": 125.0, "pocket_bottom_mm": 0.0}
    _assert_close(taught, readme, 15.0)


def test_the_tof_taught_type_finds_and_accepts_as_many_as_the_hand_written_one(real_tof_recording: Path,
                                                                             tmp_path: Path) -> None:
    """On the taught frames (the command's own report) and over the whole recording as ``palletd evaluate``
    runs it, within the thesis' ±15° and at the default ``max_yaw_deg`` (45°), the taught type (980.5 mm wide,
    pockets 141 mm high: the ToF's 16 mm pixel, see the xfail above) finds as many as the hand-written one and
    accepts at most one fewer (at 15°: 51 / 39 against 50 / 39), but for the two faces cut by the image's edge
    that the hand-written type's template matches over their part in view (frames 44 and 55, found since
    session 16: ``front_view.in_view_scores``): the taught template, its pockets 16 mm taller than the real
    ones, finds 44 (rejected: ``one_sided_face``) and not 55. At 45°: 55 / 54 against 57 / 57; at 25°: 54 / 51
    against 54 / 52. (Session 15, before them: 55 / 54 against 55 / 55 at 45°.)"""
    r, taught = _teach_tof(real_tof_recording, tmp_path)
    lines = [ln for ln in r.stderr.splitlines() if "found" in ln and "accepted" in ln]
    taught_line, hand_line = lines[-2], lines[-1]

    def counts(line: str) -> tuple[int, int]:
        f = int(line.split("found ")[1].split("/")[0])
        a = int(line.split("accepted ")[1].split("/")[0])
        return f, a

    # the hand-written type's two cut faces (docstring): at most two found and three accepted more
    cut_faces = 2
    assert (counts(taught_line)[0] >= counts(hand_line)[0] - cut_faces
            and counts(taught_line)[1] >= counts(hand_line)[1] - 1 - cut_faces)
    settings = load_config(ROOT / "tests/data/real/real-tof-plastic-pallet.toml")
    with open_source(str(real_tof_recording)) as src:
        frames = [f for f in src if not isinstance(f, FrameError)]
    hand = resolve_pallet_type(settings.pallet)
    thesis = replace(settings, estimator=replace(settings.estimator, max_yaw_deg=15.0))
    got, want = redetect(frames, thesis, taught), redetect(frames, thesis, hand)
    assert got["frames"] == want["frames"] == 59
    assert got["found"] >= want["found"] and got["accepted"] >= want["accepted"] - 1, (got, want)
    got, want = redetect(frames, settings, taught), redetect(frames, settings, hand)
    assert got["found"] >= want["found"] - cut_faces and got["accepted"] >= want["accepted"] - 1 - cut_faces, \
        (got, want)
    assert (got["found"], got["accepted"]) >= (55, 54), got
