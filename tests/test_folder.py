"""Recording folders: round trip and every kind of bad input named by file."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from appliance.geometry import Intrinsics, Mount
from drivers.base import Frame, FrameError, SourceError, StopKind
from drivers.folder import FolderSource, FolderWriter

INTR = Intrinsics(64, 48, 50.0, 51.0, 31.5, 23.5)


def _frames(n: int) -> list[Frame]:
    rng = np.random.default_rng(7)
    out = []
    for i in range(n):
        depth = rng.integers(0, 65535, size=(48, 64), dtype=np.uint16)
        depth[::7, ::5] = 0
        gt = {"timestamp_ms": 33.3 * i, "pallets": [{"type": "epal", "x_mm": 1.0 * i, "y_mm": 2.0,
                                                     "z_mm": 2000.0, "yaw_deg": -3.5, "target": True}]}
        out.append(Frame(depth, 0.001, INTR, 1000.0 + 33.3 * i, i, Mount(600, -3, 0.5), gt))
    return out


def _write(path: Path, n: int = 4) -> list[Frame]:
    frames = _frames(n)
    with FolderWriter(path, INTR, 0.001, Mount(600, -3, 0.5), fps=30.0) as w:
        for f in frames:
            w.write(f)
    return frames


def test_round_trip_keeps_pixels_intrinsics_mount_stamps_and_truth(tmp_path: Path) -> None:
    written = _write(tmp_path / "rec")
    with FolderSource(tmp_path / "rec") as src:
        read = list(src)
        assert src.stop_reason is not None and src.stop_reason.kind is StopKind.END_OF_STREAM
        assert src.mount == Mount(600, -3, 0.5)
    assert len(read) == len(written)
    for a, b in zip(written, read, strict=True):
        assert isinstance(b, Frame)
        assert np.array_equal(a.depth, b.depth)
        assert b.intrinsics == INTR
        assert b.timestamp_ms == pytest.approx(a.timestamp_ms)
        assert b.frame_number == a.frame_number
        assert b.ground_truth["pallets"] == a.ground_truth["pallets"]


def test_missing_folder_names_it(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match=r"nope.*no such directory"):
        FolderSource(tmp_path / "nope").open()


def test_missing_or_bad_camera_json(tmp_path: Path) -> None:
    (tmp_path / "depth").mkdir()
    with pytest.raises(SourceError, match=r"camera\.json: missing"):
        FolderSource(tmp_path).open()
    (tmp_path / "camera.json").write_text('{"width": 64}')
    with pytest.raises(SourceError, match=r"camera\.json: missing key 'height'"):
        FolderSource(tmp_path).open()
    (tmp_path / "camera.json").write_text(json.dumps({**INTR.to_dict(), "depth_scale_m": 0.001, "colour": 1}))
    with pytest.raises(SourceError, match=r"unknown key\(s\) colour"):
        FolderSource(tmp_path).open()
    (tmp_path / "camera.json").write_text("{not json")
    with pytest.raises(SourceError, match=r"camera\.json: not valid JSON"):
        FolderSource(tmp_path).open()


@pytest.mark.parametrize("damage", ["truncated", "wrong_size", "wrong_dtype", "colour"])
def test_bad_png_is_a_frame_error_naming_the_file_and_the_stream_goes_on(tmp_path: Path, damage: str) -> None:
    _write(tmp_path, 3)
    bad = tmp_path / "depth" / "000001.png"
    if damage == "truncated":
        bad.write_bytes(bad.read_bytes()[:100])
    elif damage == "wrong_size":
        cv2.imwrite(str(bad), np.zeros((10, 10), np.uint16))
    elif damage == "wrong_dtype":
        cv2.imwrite(str(bad), np.zeros((48, 64), np.uint8))
    else:
        cv2.imwrite(str(bad), np.zeros((48, 64, 3), np.uint8))
    with FolderSource(tmp_path) as src:
        items = list(src)
    assert [type(i) for i in items] == [Frame, FrameError, Frame]
    err = items[1]
    assert "000001.png" in err.message and "\n" not in err.message
    expected = {"truncated": "not a readable PNG", "wrong_size": "does not match intrinsics",
                "wrong_dtype": "must be uint16", "colour": "must be uint16"}[damage]
    assert expected in err.message


def test_writer_refuses_a_frame_of_the_wrong_size(tmp_path: Path) -> None:
    with FolderWriter(tmp_path, INTR, 0.001) as w, pytest.raises(ValueError, match="does not match"):
        w.write(Frame(np.zeros((4, 4), np.uint16), 0.001, INTR, 0.0, 0))


def test_reads_the_real_tof_recording(real_tof_recording: Path) -> None:
    with FolderSource(real_tof_recording) as src:
        frames = [f for f in src if isinstance(f, Frame)]
    assert len(frames) == 59
    assert frames[0].intrinsics.width == 176 and frames[0].intrinsics.fx == 160.0
    assert (frames[0].depth > 0).mean() > 0.5


def test_odometry_round_trips_and_a_bad_odometry_line_is_a_frame_error(tmp_path: Path) -> None:
    from dataclasses import replace

    from appliance.vehicle import Odometry
    frames = [replace(f, odometry=Odometry(1000.0 - i, 0.5 * i) if i != 1 else None) for i, f in enumerate(_frames(3))]
    with FolderWriter(tmp_path / "rec", INTR, 0.001, Mount(600, -3, 0.5), fps=30.0) as w:
        for f in frames:
            w.write(f)
    with FolderSource(tmp_path / "rec") as src:
        read = list(src)
    assert [f.odometry for f in read] == [Odometry(1000.0, 0.0), None, Odometry(998.0, 1.0)]
    stamps = tmp_path / "rec" / "frames.jsonl"
    lines = stamps.read_text().splitlines()
    bad = json.loads(lines[2])
    bad["odometry"] = {"speed_mm_s": "fast"}
    stamps.write_text("\n".join([*lines[:2], json.dumps(bad)]) + "\n")
    with FolderSource(tmp_path / "rec") as src:
        read = list(src)
    assert isinstance(read[0], Frame) and isinstance(read[2], FrameError)
    assert "frame 2 'odometry'" in read[2].message and "speed_mm_s" in read[2].message
