"""The CAN publisher on python-can's virtual bus, checked with the generated DBC (cantools).

The PLC side here is written independently of fieldbus.encode: frames are
decoded and encoded by cantools from the committed DBC, and the CRC is a
bit-by-bit CRC-8 SAE J1850 of its own.
"""

from __future__ import annotations

import itertools
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import cantools
import pytest
from can.interfaces.virtual import VirtualBus

from appliance.settings import CanSettings
from appliance.snapshot import Snapshot, SnapshotBox
from fieldbus.can import CanPublisher
from fieldbus.commands import CommandBox

DBC = Path(__file__).resolve().parents[1] / "fieldbus" / "palletd.dbc"
DB = cantools.database.load_file(str(DBC))
BASE = 0x300
DATA_ID = {BASE + 0: 0x0A50, BASE + 1: 0x0A51, BASE + 2: 0x0A52, BASE + 3: 0x0A53, BASE + 4: 0x0A54,
           BASE + 5: 0x0A55, BASE + 6: 0x0A56, BASE + 7: 0x0A57, BASE + 8: 0x0A58, BASE + 9: 0x0A59,
           BASE + 0x10: 0x0A60,
           BASE + 0x11: 0x0A61, BASE + 0x12: 0x0A62}


def j1850(data: bytes) -> int:
    """CRC-8 SAE J1850 computed bit by bit (independent of the table in fieldbus.encode)."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def frame_crc(frame_id: int, data: bytes) -> int:
    data_id = DATA_ID[frame_id]
    return j1850(bytes([data_id & 0xFF, data_id >> 8]) + data[1:])


def plc_frame(name: str, counter: int, **signals: float) -> can.Message:
    """A PLC frame encoded by cantools from the DBC, with the E2E CRC put into byte 0."""
    msg = DB.get_message_by_name(name)
    key = {"PLC_Command": "command", "PLC_TargetHints": "target", "PLC_Odometry": "odometry"}[name]
    values = {s.name: 0 for s in msg.signals}
    values.update({f"{key}_counter": counter, f"{key}_crc": 0})
    values.update(signals)
    data = bytearray(msg.encode(values, strict=True))
    data[0] = frame_crc(msg.frame_id, bytes(data))
    return can.Message(arbitration_id=msg.frame_id, data=bytes(data), is_extended_id=False)


class Rig:
    def __init__(self, publisher: CanPublisher, plc: can.BusABC) -> None:
        self.publisher = publisher
        self.plc = plc
        self.box = publisher.box
        self.commands = publisher.commands

    def capture(self, seconds: float) -> list[can.Message]:
        out = []
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            msg = self.plc.recv(timeout=left)
            if msg is not None:
                out.append(msg)
        return out


def wait_for(condition: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.01)
    return condition()


def _rig(stale_ms: float, bus_factory: Callable[[], can.BusABC] | None = None,
         channel: str | None = None) -> tuple[CanPublisher, can.BusABC]:
    channel = channel or f"palletd-test-{uuid.uuid4().hex[:8]}"
    settings = CanSettings(enabled=True, interface="virtual", channel=channel, period_ms=20.0, base_id=BASE)
    plc = can.Bus(interface="virtual", channel=channel)
    pub = CanPublisher(settings, SnapshotBox(), CommandBox(pallet_types=2), stale_ms=stale_ms,
                       bus_factory=bus_factory)
    return pub, plc


@pytest.fixture
def rig() -> Iterator[Rig]:
    pub, plc = _rig(stale_ms=600_000)
    pub.start()
    assert wait_for(lambda: pub.stats.opens == 1)  # frames sent before the bus exists are lost
    try:
        yield Rig(pub, plc)
    finally:
        pub.stop()
        plc.shutdown()


SNAP = Snapshot(sequence=1001, pallet_found=True, pose_valid=True, tracked_valid=True, alpha_valid=True,
                beta_valid=True, camera_ok=True, result_age=2, x_mm=1523.4, y_mm=-87.6, z_mm=72.0, yaw_deg=-3.21,
                alpha_deg=-3.28, beta_deg=96.49, distance_mm=1525.96, quality=4.56, pallets_seen=3,
                left_pocket_x_mm=1530.0, left_pocket_y_mm=110.5, right_pocket_x_mm=1516.9, right_pocket_y_mm=-285.0,
                latency_ms=37.5, fps=29.8, mode=2, beam_valid=True, width_valid=True, volume_valid=True,
                volume_occupied=True, putaway_age=0, beam_x_mm=1812.6, beam_z_mm=1305.2, beam_yaw_deg=2.25,
                clear_width_mm=1061.0, drop_x_mm=1762.6, drop_y_mm=-14.4, drop_z_mm=1355.2, volume_points=812,
                seen_fraction=0.62, pallet_type=9, type_unclear=True)


def test_frames_decoded_with_the_dbc_equal_the_published_values(rig: Rig) -> None:
    rig.box.publish(SNAP)
    time.sleep(0.1)  # let a cycle with the new snapshot start
    frames = [m for m in rig.capture(0.5) if m.arbitration_id < BASE + 0x10]
    by_id: dict[int, list[can.Message]] = {}
    for m in frames:
        by_id.setdefault(m.arbitration_id, []).append(m)
    assert sorted(by_id) == [BASE + i for i in range(10)]
    for frame_id, msgs in by_id.items():
        assert len(msgs) >= 5
        for m in msgs:
            assert m.dlc == 8 and not m.is_extended_id
            assert m.data[0] == frame_crc(frame_id, bytes(m.data)), f"bad CRC on 0x{frame_id:X}"
        counters = [m.data[1] & 0x0F for m in msgs]
        assert all((b - a) % 16 == 1 for a, b in itertools.pairwise(counters)), counters
    last = {fid: DB.decode_message(fid, bytes(msgs[-1].data)) for fid, msgs in by_id.items()}
    status, pose, angles, measure, left, right, putaway, bay, drop, ptype = (last[BASE + i] for i in range(10))
    assert status["status_sequence"] == 1001 and status["status_frame_tag"] == 1001 % 16
    assert (status["status_pallet_found"], status["status_pose_valid"], status["status_tracked_valid"],
            status["status_alpha_valid"], status["status_beta_valid"], status["status_camera_ok"],
            status["status_fault"], status["status_stale"]) == (1, 1, 1, 1, 1, 1, 0, 0)
    assert status["status_result_age"] == 2 and status["status_pallets_seen"] == 3
    assert status["status_fps"] == 30.0  # 0.5 steps
    assert (pose["pose_x"], pose["pose_y"], pose["pose_z"]) == (1523, -88, 72)
    assert angles["angles_yaw"] == pytest.approx(-3.21) and angles["angles_alpha"] == pytest.approx(-3.28)
    assert angles["angles_beta"] == pytest.approx(96.49)
    assert measure["measure_distance"] == 1526 and measure["measure_quality"] == pytest.approx(4.56)
    assert measure["measure_latency"] == pytest.approx(37.5)
    assert (left["pocket_left_x"], left["pocket_left_y"]) == (1530, 110)  # 110.5 rounds to even
    assert (right["pocket_right_x"], right["pocket_right_y"]) == (1517, -285)
    assert (putaway["putaway_beam_valid"], putaway["putaway_width_valid"], putaway["putaway_volume_valid"],
            putaway["putaway_volume_free"], putaway["putaway_volume_occupied"],
            putaway["putaway_volume_unknown"]) == (1, 1, 1, 0, 1, 0)
    assert putaway["putaway_age"] == 0 and (putaway["putaway_beam_x"], putaway["putaway_beam_z"]) == (1813, 1305)
    assert bay["putaway_bay_beam_yaw"] == pytest.approx(2.25) and bay["putaway_bay_clear_width"] == 1061
    assert bay["putaway_bay_seen"] == pytest.approx(0.62, abs=0.003) and bay["putaway_bay_mode"] == 2
    assert (drop["putaway_drop_x"], drop["putaway_drop_y"], drop["putaway_drop_z"]) == (1763, -14, 1355)
    assert (ptype["pallet_type_index"], ptype["pallet_type_unclear"]) == (9, 1)    # schema 3 (issue 19)
    # every frame of one cycle carries the same frame tag
    keys = ["status", "pose", "angles", "measure", "pocket_left", "pocket_right", "putaway", "putaway_bay",
            "putaway_drop", "pallet_type"]
    assert {d[f"{k}_frame_tag"] for d, k in zip(last.values(), keys, strict=True)} == {9}


def test_commands_from_the_plc_take_effect_and_bad_frames_are_ignored(rig: Rig) -> None:
    stats = rig.publisher.stats
    rig.plc.send(plc_frame("PLC_TargetHints", 1, target_expected_distance=1800, target_expected_lateral=-250,
                           target_tolerance=150))
    assert wait_for(lambda: rig.commands.latest().target.expected_distance_mm == 1800.0)
    target = rig.commands.latest().target
    assert target.expected_lateral_mm == -250.0 and target.tolerance_mm == 150.0

    corrupted = plc_frame("PLC_TargetHints", 2, target_expected_distance=900, target_tolerance=150)
    data = bytearray(corrupted.data)
    data[2] ^= 0x10  # one flipped bit after the CRC was computed
    rig.plc.send(can.Message(arbitration_id=corrupted.arbitration_id, data=bytes(data), is_extended_id=False))
    assert wait_for(lambda: stats.rx_bad_crc == 1)

    rig.plc.send(plc_frame("PLC_TargetHints", 1, target_expected_distance=700, target_tolerance=150))  # counter repeats
    assert wait_for(lambda: stats.rx_bad_counter == 1)

    rig.plc.send(plc_frame("PLC_Command", 3, command_enable=1, command_pallet_type=1, command_target_rule=5,
                           command_target_index=2))
    assert wait_for(lambda: rig.commands.latest().target.rule == "index")
    cmds = rig.commands.latest()
    assert (cmds.pallet_type, cmds.target.index, cmds.enabled) == (1, 2, True)
    assert cmds.target.expected_distance_mm == 1800.0  # neither the corrupted nor the repeated frame changed it

    rig.plc.send(plc_frame("PLC_Command", 4, command_enable=1, command_pallet_type=7))  # only 2 types configured
    assert wait_for(lambda: stats.rx_refused == 1)
    assert rig.commands.latest().pallet_type == 1

    rig.plc.send(plc_frame("PLC_Odometry", 5, odometry_speed=-1200, odometry_yaw_rate=12.5))
    rig.plc.send(plc_frame("PLC_Command", 6, command_enable=1, command_reset=1, command_pallet_type=1,
                           command_target_rule=5, command_target_index=2))
    assert wait_for(lambda: rig.commands.latest().reset_count == 1)
    cmds = rig.commands.latest()
    assert cmds.speed_mm_s == -1200.0 and cmds.yaw_rate_deg_s == pytest.approx(12.5) and cmds.odometry_s > 0
    assert stats.rx_accepted == 4


def test_period_is_roughly_honoured(rig: Rig) -> None:
    status = [m for m in rig.capture(1.0) if m.arbitration_id == BASE]
    assert 15 <= len(status) <= 80  # 50 expected at 20 ms; loose for a loaded test machine


def test_valid_flags_clear_on_can_when_the_feed_stalls() -> None:
    pub, plc = _rig(stale_ms=100)
    feeding = threading.Event()
    feeding.set()

    def feed() -> None:  # the loop at 30 fps, then a stall
        seq = 1
        while feeding.is_set():
            pub.box.publish(Snapshot(sequence=seq, pose_valid=True, pallet_found=True, camera_ok=True))
            seq += 1
            time.sleep(1 / 30)

    feeder = threading.Thread(target=feed)
    pub.start()
    feeder.start()
    try:
        rig = Rig(pub, plc)
        during = [DB.decode_message(m.arbitration_id, bytes(m.data)) for m in rig.capture(0.5)
                  if m.arbitration_id == BASE]
        feeding.clear()
        feeder.join()
        rig.capture(0.3)  # the stall outlasts stale_ms
        after = [DB.decode_message(m.arbitration_id, bytes(m.data)) for m in rig.capture(0.3)
                 if m.arbitration_id == BASE]
    finally:
        feeding.clear()
        pub.stop()
        plc.shutdown()
    assert any(d["status_pose_valid"] == 1 and d["status_stale"] == 0 for d in during)
    assert after and all(d["status_pose_valid"] == 0 and d["status_pallet_found"] == 0 and d["status_stale"] == 1
                         and d["status_camera_ok"] == 0 for d in after)


def test_missing_interface_backs_off_without_blocking() -> None:
    settings = CanSettings(enabled=True, interface="socketcan", channel="pdmissing0", period_ms=20.0)
    pub = CanPublisher(settings, SnapshotBox(), CommandBox(), stale_ms=100)
    t0 = time.monotonic()
    pub.start()
    assert time.monotonic() - t0 < 1.0  # start never waits for the bus
    time.sleep(1.2)
    t1 = time.monotonic()
    pub.stop()
    assert time.monotonic() - t1 < 3.0
    # 0.1 + 0.2 + 0.4 + 0.8 s of backoff: a handful of attempts, not a busy loop
    assert 2 <= pub.stats.bus_errors <= 8 and pub.stats.opens == 0
    assert "pdmissing0" in pub.stats.last_error


class FlakyBus(VirtualBus):
    """A real virtual bus whose first sends fail, as a bus-off controller's do."""

    failures = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if FlakyBus.failures > 0:
            FlakyBus.failures -= 1
            raise can.CanOperationError("Transmit buffer full")
        super().send(msg, timeout)


def test_send_failures_and_bus_off_reopen_the_bus_and_recover() -> None:
    channel = f"palletd-test-{uuid.uuid4().hex[:8]}"
    FlakyBus.failures = 12
    pub, plc = _rig(stale_ms=600_000, bus_factory=lambda: FlakyBus(channel=channel), channel=channel)
    pub.box.publish(SNAP)
    pub.start()
    try:
        rig = Rig(pub, plc)
        assert wait_for(lambda: pub.stats.opens >= 2)  # five failed cycles → reopened after a backoff
        assert wait_for(lambda: any(m.arbitration_id == BASE for m in rig.capture(0.2)))
        opens = pub.stats.opens
        plc.send(can.Message(arbitration_id=0x40, is_error_frame=True, dlc=8, data=bytes(8)))  # bus-off
        assert wait_for(lambda: pub.stats.opens > opens)
        assert wait_for(lambda: any(m.arbitration_id == BASE for m in rig.capture(0.2)))
    finally:
        pub.stop()
        plc.shutdown()
    assert pub.stats.tx_errors >= 5 and pub.stats.bus_errors >= 2
