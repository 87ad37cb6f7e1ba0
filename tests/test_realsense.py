"""RealSense drivers against real pyrealsense2: .db3 files are written here and played back.

No mocks: :class:`Db3Writer` produces the files through librealsense's own
recorder and :class:`RealSenseFileSource` reads them through its playback, so
a pixel, an intrinsic or a timestamp that does not survive shows up here.
"""

from __future__ import annotations

import sqlite3
import time
from pathlib import Path

import numpy as np
import pyrealsense2 as rs
import pytest

from appliance.geometry import Intrinsics, d415_intrinsics
from appliance.settings import RS_FILTERS
from drivers.base import Frame, SourceError, StopKind
from drivers.realsense import (
    Db3Writer,
    RealSenseFileSource,
    RealSenseLiveSource,
    _FrameConverter,
    make_filter,
)

# float32-exact values: librealsense keeps intrinsics as float32, so these must come back unchanged
INTR_FULL = Intrinsics(848, 480, 612.25, 611.5, 423.75, 239.125, "brown_conrady", (0.0, 0.0, 0.0, 0.0, 0.0))
INTR_SMALL = d415_intrinsics(848, 480).scaled(64, 48)  # not float32-exact: compared to float32 precision


def _random_frames(intr: Intrinsics, n: int, scale: float, seed: int = 3) -> list[Frame]:
    """Incompressible depth, with the extremes (0 = no data, 65535) and holes in it."""
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        depth = rng.integers(0, 65536, size=(intr.height, intr.width), dtype=np.uint16)
        depth[:: 11, :: 3] = 0
        depth[0, :4] = (0, 1, 65534, 65535)
        frames.append(Frame(depth, scale, intr, 1.7e12 + i * 33.333333 + 0.000123, 1000 + 2 * i))
    return frames


def _gradient_frames(intr: Intrinsics, n: int, scale: float) -> list[Frame]:
    """Smooth ramps (what the compressed writer squeezes hardest) plus a no-data band."""
    v, u = np.mgrid[0 : intr.height, 0 : intr.width]
    frames = []
    for i in range(n):
        depth = ((u * 37 + v * 11 + i * 101) % 65536).astype(np.uint16)
        depth[intr.height // 3 : intr.height // 2, :] = 0
        frames.append(Frame(depth, scale, intr, 5000.0 + i * 1000.0 / 30.0, i))
    return frames


def _write(path: Path, frames: list[Frame]) -> Path:
    with Db3Writer(path, frames[0].intrinsics, frames[0].depth_scale_m) as w:
        for f in frames:
            w.write(f)
    assert w.count == len(frames)
    return path


def _play(path: Path, **kw: object) -> tuple[list[Frame], RealSenseFileSource]:
    src = RealSenseFileSource(path, **kw)  # type: ignore[arg-type]
    with src:
        got = list(src)
    return got, src  # type: ignore[return-value]


def _assert_same(got: list[Frame], sent: list[Frame], exact_intrinsics: bool) -> None:
    assert len(got) == len(sent)
    for g, s in zip(got, sent, strict=True):
        assert isinstance(g, Frame)
        assert g.depth.dtype == np.uint16
        assert np.array_equal(g.depth, s.depth), f"pixels differ in frame {s.frame_number}"
        assert g.frame_number == s.frame_number
        assert abs(g.timestamp_ms - s.timestamp_ms) <= 1e-6  # stored to the nanosecond
        gi, si = g.intrinsics, s.intrinsics
        assert (gi.width, gi.height) == (si.width, si.height)
        for name in ("fx", "fy", "cx", "cy"):
            if exact_intrinsics:
                assert getattr(gi, name) == getattr(si, name), name
            else:
                assert getattr(gi, name) == pytest.approx(getattr(si, name), rel=1e-6), name


def test_full_size_random_depth_round_trips_every_pixel_stamp_and_intrinsic(tmp_path: Path) -> None:
    sent = _random_frames(INTR_FULL, 12, 0.00025)
    got, src = _play(_write(tmp_path / "full.db3", sent))
    _assert_same(got, sent, exact_intrinsics=True)
    assert got[0].intrinsics == INTR_FULL
    assert src.intrinsics == INTR_FULL
    assert src.depth_scale_m == 0.00025 and all(f.depth_scale_m == 0.00025 for f in got)
    assert src.stop_reason is not None and src.stop_reason.kind is StopKind.END_OF_STREAM
    assert "12 frames" in src.stop_reason.message


def test_small_gradient_round_trips_with_default_scale(tmp_path: Path) -> None:
    sent = _gradient_frames(INTR_SMALL, 15, 0.001)
    got, src = _play(_write(tmp_path / "small.db3", sent))
    _assert_same(got, sent, exact_intrinsics=False)
    assert src.depth_scale_m == 0.001
    assert got[0].intrinsics.distortion_model == "none"


def test_close_flushes_every_frame_into_the_file(tmp_path: Path) -> None:
    """The recorder queues frames; close() must leave all of them in the SQLite file, read back at once."""
    path = tmp_path / "flush.db3"
    sent = _random_frames(INTR_FULL, 20, 0.001, seed=9)
    w = Db3Writer(path, INTR_FULL, 0.001)
    for f in sent:
        w.write(f)
    w.close()
    w.close()  # idempotent
    with sqlite3.connect(path) as db:
        (n,) = db.execute("SELECT COUNT(*) FROM messages JOIN topics ON topic_id = topics.id "
                          "WHERE topics.name LIKE '%/image/data%'").fetchone()
    assert n == 20
    got, _ = _play(path)
    assert [f.frame_number for f in got] == [f.frame_number for f in sent]
    with pytest.raises(ValueError, match="closed"):
        w.write(sent[0])


def test_slow_reader_loses_nothing(tmp_path: Path) -> None:
    """Playback is not real time: a reader slower than the recording still gets every frame."""
    sent = _random_frames(INTR_SMALL, 12, 0.001)
    path = _write(tmp_path / "slow.db3", sent)
    with RealSenseFileSource(path) as src:
        got = []
        for item in src:
            got.append(item)
            time.sleep(0.03)
    assert [f.frame_number for f in got] == [f.frame_number for f in sent]


def test_a_reader_busy_right_after_open_loses_nothing(tmp_path: Path) -> None:
    """Real time is switched off before playback starts, not after (then the first frames were lost)."""
    sent = _random_frames(INTR_FULL, 20, 0.001, seed=4)
    path = _write(tmp_path / "busy.db3", sent)
    for _ in range(3):
        with RealSenseFileSource(path) as src:
            time.sleep(0.05)
            assert [f.frame_number for f in src] == [f.frame_number for f in sent]  # type: ignore[union-attr]


def test_end_is_detected_quickly_and_stays_ended(tmp_path: Path) -> None:
    path = _write(tmp_path / "end.db3", _gradient_frames(INTR_SMALL, 10, 0.001))
    src = RealSenseFileSource(path)
    src.open()
    for _ in range(10):
        assert isinstance(src.read(), Frame)
    t = time.monotonic()
    assert src.read() is None
    assert time.monotonic() - t < 2.0
    assert src.read() is None
    src.close()
    assert src.stop_reason is not None and src.stop_reason.kind is StopKind.END_OF_STREAM


def test_loop_restarts_the_file(tmp_path: Path) -> None:
    sent = _gradient_frames(INTR_SMALL, 10, 0.001)
    path = _write(tmp_path / "loop.db3", sent)
    with RealSenseFileSource(path, loop=True) as src:
        got = [src.read() for _ in range(25)]
    assert [f.frame_number for f in got] == [i % 10 for i in range(25)]  # type: ignore[union-attr]
    assert np.array_equal(got[12].depth, sent[2].depth)  # type: ignore[union-attr]


def test_writer_rejects_what_the_recording_cannot_hold(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"only ROS2 \.db3"):
        Db3Writer(tmp_path / "x.bag", INTR_SMALL, 0.001)
    with pytest.raises(OSError, match="does not exist"):
        Db3Writer(tmp_path / "no" / "x.db3", INTR_SMALL, 0.001)
    with Db3Writer(tmp_path / "x.db3", INTR_SMALL, 0.001) as w:
        wrong_size = Frame(np.zeros((10, 10), np.uint16), 0.001, INTR_SMALL, 0.0, 0)
        with pytest.raises(ValueError, match="does not match"):
            w.write(wrong_size)
        wrong_scale = Frame(np.zeros((48, 64), np.uint16), 0.0001, INTR_SMALL, 0.0, 0)
        with pytest.raises(ValueError, match="depth scale"):
            w.write(wrong_scale)


@pytest.mark.parametrize(("name", "content"), [
    ("x.db3", None),                                   # random bytes
    ("picture.db3", b"\x89PNG\r\n\x1a\n" + bytes(64)),  # a PNG renamed
    ("x.bag", None),
    ("empty.db3", b""),
    ("notes.txt", b"hello"),
])
def test_a_file_that_is_not_a_recording_is_refused_by_name(tmp_path: Path, name: str, content: bytes | None) -> None:
    path = tmp_path / name
    path.write_bytes(np.random.default_rng(0).bytes(4096) if content is None else content)
    with pytest.raises(SourceError) as err:
        RealSenseFileSource(path).open()
    assert str(path) in str(err.value)
    assert "\n" not in str(err.value)


def test_an_sqlite_file_without_a_recording_is_refused_by_name(tmp_path: Path) -> None:
    """Passes the magic check, so this is librealsense's own refusal, cut to one line."""
    path = tmp_path / "other.db3"
    with sqlite3.connect(path) as db:
        db.execute("CREATE TABLE t (x INTEGER)")
    with pytest.raises(SourceError) as err:
        RealSenseFileSource(path).open()
    msg = str(err.value)
    assert msg.startswith(f"{path}: cannot play as a RealSense recording")
    assert "\n" not in msg and len(msg) < 500


def test_a_missing_file_is_named(tmp_path: Path) -> None:
    path = tmp_path / "gone.db3"
    with pytest.raises(SourceError, match="no such file") as err:
        RealSenseFileSource(path).open()
    assert str(path) in str(err.value)
    assert not path.exists()  # opening must not create it


def _connected() -> int:
    return len(rs.context().query_devices())


@pytest.mark.skipif(_connected() > 0, reason="a RealSense device is connected: the no-device path cannot be tested")
@pytest.mark.parametrize("serial", ["", "012345678901"])
def test_live_source_without_a_camera_fails_fast_and_clearly(serial: str) -> None:
    src = RealSenseLiveSource(serial=serial, filters=["decimation", "spatial"])
    t = time.monotonic()
    with pytest.raises(SourceError, match="no RealSense device connected") as err:
        src.open()
    assert time.monotonic() - t < 3.0
    assert "D415" in str(err.value)
    assert src.read() is None


def test_unknown_filter_is_refused_before_any_device_work() -> None:
    with pytest.raises(SourceError, match="unknown RealSense filter 'median'"):
        RealSenseLiveSource(filters=["median"])
    assert [type(make_filter(n)).__name__ for n in RS_FILTERS] == [
        "decimation_filter", "spatial_filter", "temporal_filter", "hole_filling_filter", "threshold_filter"]


def test_decimated_frames_carry_their_own_intrinsics(tmp_path: Path) -> None:
    """The live path reads intrinsics from each (filtered) frame; decimation halves them."""
    path = _write(tmp_path / "dec.db3", _gradient_frames(INTR_FULL, 3, 0.001))
    cfg = rs.config()
    cfg.enable_device_from_file(str(path), repeat_playback=False)
    pipe = rs.pipeline()
    pipe.start(cfg).get_device().as_playback().set_real_time(False)
    try:
        ok, frames = pipe.try_wait_for_frames(2000)
        assert ok
        out = make_filter("decimation").process(frames.get_depth_frame())
        frame = _FrameConverter("test", 0.001).convert(out)
    finally:
        pipe.stop()
    assert isinstance(frame, Frame)
    assert frame.depth.shape == (240, 424)
    assert (frame.intrinsics.width, frame.intrinsics.height) == (424, 240)
    assert frame.intrinsics.fx == pytest.approx(INTR_FULL.fx / 2, rel=1e-3)
