"""Source factory (settings and command-line words) and ``palletd record``, end to end."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from appliance.cli import main
from appliance.geometry import Intrinsics
from appliance.settings import SourceSettings
from drivers.base import Frame, SourceError
from drivers.factory import SPEC_FORMS, settings_from_spec, source_from_settings, source_from_spec
from drivers.folder import FolderSource, FolderWriter
from drivers.realsense import Db3Writer, RealSenseFileSource, RealSenseLiveSource

INTR = Intrinsics(64, 48, 50.25, 51.5, 31.5, 23.5)


def _folder(path: Path, n: int = 6) -> list[Frame]:
    rng = np.random.default_rng(5)
    frames = [Frame(rng.integers(0, 65536, (48, 64), dtype=np.uint16), 0.001, INTR, 100.0 + 33.25 * i, i)
              for i in range(n)]
    with FolderWriter(path, INTR, 0.001, fps=30.0) as w:
        for f in frames:
            w.write(f)
    return frames


def _db3(path: Path) -> Path:
    with Db3Writer(path, INTR, 0.001) as w:
        w.write(Frame(np.ones((48, 64), np.uint16), 0.001, INTR, 0.0, 0))
    return path


def test_folder_spec(tmp_path: Path) -> None:
    _folder(tmp_path / "rec")
    src = source_from_spec(str(tmp_path / "rec"))
    assert isinstance(src, FolderSource) and not src.loop
    assert source_from_spec(str(tmp_path / "rec"), loop=True).loop  # type: ignore[attr-defined]


def test_recording_file_specs(tmp_path: Path) -> None:
    src = source_from_spec(str(_db3(tmp_path / "a.db3")))
    assert isinstance(src, RealSenseFileSource)
    (tmp_path / "viewer.BAG").write_bytes(b"#ROSBAG V2.0\n")
    assert isinstance(source_from_spec(str(tmp_path / "viewer.BAG")), RealSenseFileSource)


def test_missing_recording_is_named(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match="no such file") as err:
        source_from_spec(str(tmp_path / "gone.db3"))
    assert str(tmp_path / "gone.db3") in str(err.value)


def test_camera_specs() -> None:
    src = source_from_spec("d415")
    assert isinstance(src, RealSenseLiveSource) and src.serial == ""
    src = source_from_spec("D415:817612070123", width=640, height=360)
    assert isinstance(src, RealSenseLiveSource)
    assert (src.serial, src.width, src.height) == ("817612070123", 640, 360)


def test_simulator_specs() -> None:
    from drivers.simulator import SimulatedD415
    src = source_from_spec("sim:pair:7")
    assert isinstance(src, SimulatedD415)
    assert (src.scenario, src.seed, src.realtime) == ("pair", 7, False)
    src = source_from_spec("sim:floor")
    assert (src.scenario, src.seed) == ("floor", 0)  # type: ignore[attr-defined]
    assert settings_from_spec("sim:rack:3", realtime=True).realtime


@pytest.mark.parametrize("spec", ["bogus", "/no/such/place", "", "camera", "d416"])
def test_unknown_spec_lists_the_accepted_forms(spec: str) -> None:
    with pytest.raises(SourceError) as err:
        source_from_spec(spec)
    msg = str(err.value)
    for form in SPEC_FORMS:
        assert form in msg


@pytest.mark.parametrize(("spec", "words"), [
    ("sim:nosuch", "unknown scenario 'nosuch'"),
    ("sim:floor:x", "seed must be a whole number"),
    ("sim:floor:-1", "seed must be >= 0"),
    ("sim:", "sim:SCENARIO"),
    ("sim:floor:1:2", "sim:SCENARIO"),
])
def test_bad_simulator_spec_is_named(spec: str, words: str) -> None:
    with pytest.raises(SourceError, match=words) as err:
        source_from_spec(spec)
    assert repr(spec) in str(err.value)


def test_a_file_of_another_kind_is_refused(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(SourceError, match=r"not \.bag or \.db3"):
        source_from_spec(str(tmp_path / "notes.txt"))


def test_unknown_override_is_a_programming_error() -> None:
    with pytest.raises(TypeError, match="colour"):
        source_from_spec("d415", colour=True)


def test_settings_kinds(tmp_path: Path) -> None:
    from drivers.simulator import SimulatedD415
    _folder(tmp_path / "rec")
    sim = source_from_settings(SourceSettings(kind="simulator", scenario="rack", seed=4, width=424, height=240))
    assert isinstance(sim, SimulatedD415) and sim.intrinsics.width == 424
    assert isinstance(source_from_settings(SourceSettings(kind="folder", path=str(tmp_path / "rec"), loop=True)),
                      FolderSource)
    assert isinstance(source_from_settings(SourceSettings(kind="realsense-file", path="x.db3")), RealSenseFileSource)
    live = source_from_settings(SourceSettings(kind="d415", serial="42", filters=["decimation"], fps=15.0))
    assert isinstance(live, RealSenseLiveSource) and (live.serial, live.fps, live.filter_names) == (
        "42", 15.0, ["decimation"])
    with pytest.raises(SourceError, match="needs a path"):
        source_from_settings(SourceSettings(kind="folder"))
    with pytest.raises(SourceError, match="unknown source kind"):
        source_from_settings(SourceSettings(kind="webcam"))


def test_record_folder_round_trips(tmp_path: Path) -> None:
    sent = _folder(tmp_path / "rec")
    out = tmp_path / "out.db3"
    assert main(["record", str(tmp_path / "rec"), "--out", str(out)]) == 0
    with RealSenseFileSource(out) as src:
        got = list(src)
    assert len(got) == len(sent)
    for g, s in zip(got, sent, strict=True):
        assert isinstance(g, Frame)
        assert np.array_equal(g.depth, s.depth)
        assert (g.frame_number, g.timestamp_ms, g.depth_scale_m) == (s.frame_number, s.timestamp_ms, 0.001)
        assert g.intrinsics == INTR


def test_record_stops_after_n_frames(tmp_path: Path) -> None:
    _folder(tmp_path / "rec")
    out = tmp_path / "three.db3"
    assert main(["record", str(tmp_path / "rec"), "--out", str(out), "--frames", "3"]) == 0
    with RealSenseFileSource(out) as src:
        assert [f.frame_number for f in src] == [0, 1, 2]  # type: ignore[union-attr]


def test_record_from_the_simulator(tmp_path: Path) -> None:
    out = tmp_path / "sim.db3"
    assert main(["record", "sim:floor:2", "--out", str(out), "--frames", "2"]) == 0
    with RealSenseFileSource(out) as src:
        got = list(src)
    assert len(got) == 2 and got[0].depth.shape == (480, 848)  # type: ignore[union-attr]


def test_record_refuses_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _folder(tmp_path / "rec")
    assert main(["record", str(tmp_path / "rec"), "--out", str(tmp_path / "x.bag")]) == 2
    assert ".db3" in capsys.readouterr().err
    assert main(["record", "nowhere", "--out", str(tmp_path / "x.db3")]) == 3
    assert "accepted:" in capsys.readouterr().err
    assert not (tmp_path / "x.db3").exists()
