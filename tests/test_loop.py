"""The perception loop: newest frame wins, bad frames and crashing stages do not stop it."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from appliance.geometry import Intrinsics
from appliance.loop import Mailbox, PerceptionLoop
from drivers.base import Frame, StopKind
from drivers.folder import FolderSource, FolderWriter

INTR = Intrinsics(32, 24, 30.0, 30.0, 15.5, 11.5)


def _recording(path: Path, n: int) -> Path:
    with FolderWriter(path, INTR, 0.001, fps=30.0) as w:
        for i in range(n):
            w.write(Frame(np.full((24, 32), 1000 + i, np.uint16), 0.001, INTR, i * 33.3, i))
    return path


def test_mailbox_keeps_only_the_newest() -> None:
    box = Mailbox()
    for i in range(5):
        box.put(Frame(np.zeros((24, 32), np.uint16), 0.001, INTR, 0.0, i))
    item = box.take(0.01)
    assert isinstance(item, Frame) and item.frame_number == 4
    assert box.dropped == 4
    assert box.take(0.01) is None


def test_slow_processing_drops_old_frames_instead_of_queueing(tmp_path: Path) -> None:
    seen: list[int] = []

    def slow(frame: Frame) -> dict:
        seen.append(frame.frame_number)
        time.sleep(0.01)
        return {}

    src = FolderSource(_recording(tmp_path / "rec", 200))
    src.open()
    loop = PerceptionLoop(src, process=slow, status_interval_s=0)
    reason = loop.run()
    assert reason is not None and reason.kind is StopKind.END_OF_STREAM
    assert seen == sorted(seen) and len(seen) < 200
    assert loop.stats.dropped > 0
    assert len(seen) + loop.mailbox.dropped <= 200


def test_corrupt_frames_and_stage_exceptions_are_counted_and_the_loop_goes_on(tmp_path: Path) -> None:
    rec = _recording(tmp_path / "rec", 6)
    (rec / "depth" / "000002.png").write_bytes(b"\x89PNG broken")
    cv2.imwrite(str(rec / "depth" / "000003.png"), np.zeros((5, 5), np.uint16))
    done: list[int] = []

    def flaky(frame: Frame) -> dict:
        if frame.frame_number == 4:
            raise RuntimeError("stage blew up")
        time.sleep(0.002)
        return {"found": False}

    src = FolderSource(rec)
    src.open()
    # wrap read() so the capture thread never outruns processing in this test
    read = src.read
    src.read = lambda: (time.sleep(0.02), read())[1]  # type: ignore[method-assign]
    loop = PerceptionLoop(src, process=flaky, on_result=lambda r: done.append(r["frame"]), status_interval_s=0)
    loop.run()
    assert done == [0, 1, 5]
    assert loop.stats.frame_errors == 3
    assert "stage blew up" in loop.stats.last_error or "000003.png" in loop.stats.last_error
    assert "frames=4" in loop.status_line()


def test_a_stalled_source_is_reported_once_per_stall(tmp_path: Path) -> None:
    src = FolderSource(_recording(tmp_path / "rec", 3))
    src.open()
    read = src.read
    calls = {"n": 0}

    def stalling() -> Frame | None:
        calls["n"] += 1
        if calls["n"] == 2:
            time.sleep(0.5)   # the camera hangs for 500 ms
        return read()

    src.read = stalling  # type: ignore[method-assign]
    stalls: list[float] = []
    loop = PerceptionLoop(src, status_interval_s=0, on_stall=stalls.append, stall_after_s=0.2)
    loop.run()
    assert len(stalls) == 1 and stalls[0] > 0.2
    assert loop.stats.frames + loop.mailbox.dropped == 3


class FlakySource(FolderSource):
    """A recording whose 'cable' fails: read() raises once, then open() fails once, then all is well."""

    def __init__(self, path: Path) -> None:
        super().__init__(path, loop=True)
        self.reads = 0
        self.opens = 0

    def open(self) -> None:
        self.opens += 1
        if self.opens == 2:
            from drivers.base import SourceError
            raise SourceError("no RealSense device connected")
        super().open()

    def read(self) -> Frame | None:
        self.reads += 1
        if self.reads == 5:
            raise RuntimeError("USB transfer failed")
        return super().read()


def test_a_failing_source_is_reopened_with_backoff_and_frames_flow_again(tmp_path: Path, monkeypatch) -> None:
    import appliance.loop as loop_mod
    monkeypatch.setattr(loop_mod, "RECONNECT_FIRST_S", 0.05)
    src = FlakySource(_recording(tmp_path / "rec", 3))
    src.open()
    stalls: list[float] = []
    loop = PerceptionLoop(src, status_interval_s=0, reconnect=True, on_stall=stalls.append, stall_after_s=0.04)
    loop.run(max_frames=12)
    assert loop.stats.frames == 12
    assert loop.stats.reconnects == 2        # the failed reopen was retried
    assert src.opens == 3
    assert "no RealSense device connected" in loop.stats.last_error or "USB" in loop.stats.last_error
    assert stalls, "the gap while reconnecting is reported as a stall"
    assert "reconnects=2" in loop.status_line()


def test_without_reconnect_a_failing_source_ends_the_loop(tmp_path: Path) -> None:
    src = FlakySource(_recording(tmp_path / "rec", 3))
    src.open()
    loop = PerceptionLoop(src, status_interval_s=0)
    loop.run()
    assert loop.stats.frames + loop.mailbox.dropped == 4
    assert "USB transfer failed" in loop.stats.last_error
