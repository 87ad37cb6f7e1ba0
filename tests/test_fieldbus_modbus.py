"""The Modbus TCP server on loopback, read and written by real clients (mbpoll, pymodbus, raw sockets)."""

from __future__ import annotations

import asyncio
import socket
import struct
import threading
import time
from collections.abc import Iterator

import pytest
from pymodbus.client import AsyncModbusTcpClient

from appliance.settings import ModbusSettings
from appliance.snapshot import Snapshot, SnapshotBox
from fieldbus.commands import CommandBox
from fieldbus.encode import decode_input_registers
from fieldbus.modbus import ModbusPublisher
from tests.mbpoll import UNIT, mbpoll, mbpoll_missing

N_INPUT = 50


class Running:
    def __init__(self, publisher: ModbusPublisher) -> None:
        self.publisher = publisher
        self.box = publisher.box
        self.commands = publisher.commands
        self.port = publisher.port


def _start(stale_ms: float) -> ModbusPublisher:
    box = SnapshotBox()
    pub = ModbusPublisher(ModbusSettings(host="127.0.0.1", port=0, unit_id=UNIT), box, CommandBox(pallet_types=2),
                          stale_ms=stale_ms)
    pub.start()
    return pub


@pytest.fixture
def server() -> Iterator[Running]:
    """A server whose data never goes stale during a test (staleness has its own test)."""
    pub = _start(stale_ms=600_000)
    try:
        yield Running(pub)
    finally:
        pub.stop()


SNAP = Snapshot(sequence=4242, pallet_found=True, pose_valid=True, tracked_valid=True, alpha_valid=True,
                beta_valid=False, camera_ok=True, result_age=0, timestamp_ms=123_456_789.0, x_mm=1523.46,
                y_mm=-87.3, z_mm=72.0, yaw_deg=-3.21, alpha_deg=-3.28, beta_deg=96.49, distance_mm=1525.96,
                quality=4.56, pallets_seen=1, left_pocket_x_mm=1530.0, left_pocket_y_mm=110.5,
                right_pocket_x_mm=1516.9, right_pocket_y_mm=-285.0, latency_ms=37.5, fps=29.8)


@mbpoll_missing
def test_mbpoll_reads_the_published_frame(server: Running) -> None:
    server.box.publish(SNAP)
    rc, out, regs = mbpoll(server.port, "-t", "3", "-r", "0", "-c", str(N_INPUT))
    assert rc == 0, out
    assert len(regs) == N_INPUT
    assert regs[0] == regs[N_INPUT - 1] == 4242
    assert regs[1] == 0b10_1111  # pallet_found, pose_valid, tracked_valid, alpha_valid, camera_ok
    assert regs[2] == 0 and regs[3] == 1
    assert (regs[4] << 16 | regs[5]) == 123_456_789
    assert regs[12] == (-321) & 0xFFFF and regs[13] == (-328) & 0xFFFF and regs[14] == 9649
    assert regs[15] == 456 and regs[26] == 375 and regs[27] == 2980
    # 32-bit values decoded by mbpoll itself (high word first = mbpoll -B)
    rc, out, ints = mbpoll(server.port, "-t", "3:int", "-B", "-r", "6", "-c", "3")
    assert rc == 0, out
    assert ints == {6: 15235, 8: -873, 10: 720}  # x, y, z in 0.1 mm
    rc, out, ints = mbpoll(server.port, "-t", "3:int", "-B", "-r", "16", "-c", "5")
    assert rc == 0, out
    assert ints == {16: 15260, 18: 15300, 20: 1105, 22: 15169, 24: -2850}


@mbpoll_missing
def test_mbpoll_writes_commands_and_reads_them_back(server: Running) -> None:
    rc, out, _ = mbpoll(server.port, "-t", "4", "-r", "5", write=(1800,))  # FC6
    assert rc == 0, out
    assert server.commands.latest().target.expected_distance_mm == 1800.0
    rc, out, _ = mbpoll(server.port, "-t", "4", "-r", "5", write=(1200, (-300) & 0xFFFF, 250))  # FC16
    assert rc == 0, out
    target = server.commands.latest().target
    assert (target.expected_distance_mm, target.expected_lateral_mm, target.tolerance_mm) == (1200.0, -300.0, 250.0)
    rc, out, _ = mbpoll(server.port, "-t", "4", "-r", "3", write=(4,))
    assert rc == 0 and server.commands.latest().target.rule == "expected", out
    server.commands.apply("can", {"speed_mm_s": -750})  # set over CAN, visible over Modbus
    rc, out, regs = mbpoll(server.port, "-t", "4", "-r", "0", "-c", "10")
    assert rc == 0, out
    assert regs == {0: 1, 1: 0, 2: 0, 3: 4, 4: 0, 5: 1200, 6: (-300) & 0xFFFF, 7: 250, 8: (-750) & 0xFFFF, 9: 0}


@mbpoll_missing
def test_mbpoll_out_of_range_write_gets_illegal_data_value_and_keeps_the_value(server: Running) -> None:
    before = server.commands.latest()
    rc, out, _ = mbpoll(server.port, "-t", "4", "-r", "7", write=(0,))  # tolerance must be >= 1 mm
    assert rc != 0 and "Illegal data value" in out, out
    rc, out, _ = mbpoll(server.port, "-t", "4", "-r", "2", write=(2,))  # only 2 pallet types configured
    assert rc != 0 and "Illegal data value" in out, out
    # one bad value in an FC16 block refuses the whole block
    rc, out, _ = mbpoll(server.port, "-t", "4", "-r", "5", write=(1000, 6000))
    assert rc != 0 and "Illegal data value" in out, out
    after = server.commands.latest()
    assert after == before
    assert server.publisher.refused == 3
    rc, out, regs = mbpoll(server.port, "-t", "4", "-r", "5", "-c", "3")
    assert rc == 0 and regs == {5: 2000, 6: 0, 7: 300}, out


@mbpoll_missing
def test_mbpoll_unmapped_addresses_get_illegal_data_address(server: Running) -> None:
    for options in (("-t", "3", "-r", "50"), ("-t", "3", "-r", "48", "-c", "3"), ("-t", "4", "-r", "20"),
                    ("-t", "0", "-r", "0"), ("-t", "1", "-r", "0")):
        rc, out, _ = mbpoll(server.port, *options)
        assert rc != 0 and "Illegal data address" in out, (options, out)
    rc, out, _ = mbpoll(server.port, "-t", "4", "-r", "20", write=(1,))
    assert rc != 0 and "Illegal data address" in out, out
    rc, out, _ = mbpoll(server.port, "-t", "4", "-r", "19", write=(1, 1))  # runs past the last command (box_yaw)
    assert rc != 0 and "Illegal data address" in out, out


def _frame(seq: int) -> Snapshot:
    """A snapshot whose every value is a function of its sequence, so any mixing shows."""
    return Snapshot(sequence=seq, pose_valid=bool(seq % 2), x_mm=seq * 1.0, y_mm=-seq * 2.0, z_mm=seq % 500,
                    yaw_deg=(seq % 300) * 0.01, distance_mm=seq * 3.0, latency_ms=(seq % 600) * 0.1,
                    result_age=seq % 256)


def _consistent(regs: list[int]) -> bool:
    v = decode_input_registers(regs)
    seq = int(v["sequence"])
    if regs[0] != regs[-1]:
        return False
    return (v["x"], v["y"], v["distance"], v["result_age"]) == pytest.approx(
        (seq * 1.0, -seq * 2.0, seq * 3.0, seq % 256))


def test_sixteen_clients_at_50_hz_never_see_mixed_frames_nor_miss_one() -> None:
    """16 pymodbus clients poll the whole block at 50 Hz while a thread publishes 60 frames at 30 fps.

    No read may mix two frames (sequence at both ends and every value match
    one frame), no client may go back to an older frame, and the server may
    miss no frame: every read that was sent and answered entirely while frame
    k was the latest must return frame k. (Whether some client happened to
    poll inside each 33 ms window depends on the OS scheduler of a loaded
    test machine, not on the server, so that is only checked loosely.)
    """
    pub = _start(stale_ms=600_000)
    pub.box.publish(_frame(0))
    after_publish: dict[int, float] = {0: time.monotonic()}
    before_publish: dict[int, float] = {}

    def camera() -> None:  # the loop at 30 fps
        for seq in range(1, 61):
            before_publish[seq] = time.monotonic()
            pub.box.publish(_frame(seq))
            after_publish[seq] = time.monotonic()
            time.sleep(1 / 30)

    async def client(reads: list[tuple[float, float, int]], bad: list[list[int]], errors: list[str],
                     done: asyncio.Event) -> None:
        c = AsyncModbusTcpClient("127.0.0.1", port=pub.port, timeout=10)
        await c.connect()
        try:
            while not done.is_set():
                t0 = time.monotonic()
                rr = await c.read_input_registers(0, count=N_INPUT, device_id=UNIT)
                t1 = time.monotonic()
                if rr.isError():
                    errors.append(str(rr))
                else:
                    reads.append((t0, t1, rr.registers[0]))
                    if not _consistent(rr.registers):
                        bad.append(rr.registers)
                await asyncio.sleep(0.02)
        finally:
            c.close()

    async def main() -> tuple[list[list[tuple[float, float, int]]], list[list[int]], list[str]]:
        per_client: list[list[tuple[float, float, int]]] = [[] for _ in range(16)]
        bad: list[list[int]] = []
        errors: list[str] = []
        done = asyncio.Event()
        tasks = [asyncio.create_task(client(per_client[i], bad, errors, done)) for i in range(16)]
        await asyncio.sleep(0.3)  # all connected and polling before the first frame
        cam = threading.Thread(target=camera)
        cam.start()
        await asyncio.to_thread(cam.join, 60)
        await asyncio.sleep(0.2)
        done.set()
        await asyncio.gather(*tasks)
        return per_client, bad, errors

    try:
        per_client, bad, errors = asyncio.run(main())
    finally:
        pub.stop()
    assert not errors
    assert not bad, f"{len(bad)} reads mixed two frames, e.g. {bad[0]}"
    assert len(after_publish) == 61
    for reads in per_client:
        seqs = [seq for _, _, seq in reads]
        assert seqs == sorted(seqs), "a client saw an older frame after a newer one"
        assert len(reads) > 20  # every client really polled through the run
    missed = []
    for t0, t1, seq in (r for reads in per_client for r in reads):
        for k in range(60):
            if after_publish[k] <= t0 and t1 <= before_publish[k + 1] and seq != k:
                missed.append((k, seq))
    assert not missed, f"reads inside frame k's window returned another frame: {missed[:5]}"
    seen = {seq for reads in per_client for _, _, seq in reads}
    assert len(seen & set(range(1, 61))) >= 30, f"only {len(seen)} of 60 frames were ever read"


def _mbap(length: int, unit: int = UNIT, tid: int = 1, protocol: int = 0) -> bytes:
    return struct.pack(">HHHB", tid, protocol, length, unit)


def _answer(sock: socket.socket, timeout_s: float = 8.0) -> bytes | None:
    """The server's reply; b"" when it closed the connection, None when it stayed silent."""
    sock.settimeout(timeout_s)
    try:
        return sock.recv(512)
    except TimeoutError:
        return None
    except ConnectionResetError:
        return b""


def _good_read(port: int, sock: socket.socket | None = None) -> list[int]:
    own = sock is None
    s = sock or socket.create_connection(("127.0.0.1", port), timeout=10)
    try:
        s.settimeout(10)
        s.sendall(_mbap(6, tid=77) + struct.pack(">BHH", 4, 0, N_INPUT))
        reply = s.recv(512)
        assert reply[:2] == b"\x00\x4d" and reply[7] == 4, reply.hex()
        return list(struct.unpack(f">{N_INPUT}H", reply[9:9 + 2 * N_INPUT]))
    finally:
        if own:
            s.close()


def test_malformed_modbus_tcp_is_answered_or_closed_and_others_keep_being_served(server: Running) -> None:
    server.box.publish(SNAP)
    bystander = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    assert _good_read(server.port, bystander)[0] == 4242
    cases = {
        "short MBAP header": b"\x00\x01\x00",
        "length field shorter than the PDU": _mbap(1) + struct.pack(">BHH", 4, 0, 2),
        "length field longer than what follows": _mbap(200) + struct.pack(">BHH", 4, 0, 2),
        "protocol id not Modbus": _mbap(6, protocol=7) + struct.pack(">BHH", 4, 0, 2),
        "unknown function code": _mbap(6) + struct.pack(">BHH", 0x63, 0, 2),
        "over-long read (count 200)": _mbap(6) + struct.pack(">BHH", 4, 0, 200),
        "over-long write (125 registers, MBAP length 257)":
            _mbap(257) + struct.pack(">BHHB", 16, 0, 125, 250) + bytes(250),
        "over-long frame (2000 bytes)": _mbap(2000) + bytes(2000),
    }
    socks = {}
    for name, data in cases.items():
        s = socket.create_connection(("127.0.0.1", server.port), timeout=10)
        s.sendall(data)
        socks[name] = s
    time.sleep(3.0)  # past the server's 2 s limit for an unfinished frame
    outcome = {}
    for name, s in socks.items():
        reply = _answer(s, timeout_s=1.0)
        if reply:
            assert reply[7] & 0x80, (name, reply.hex())  # a Modbus exception response
            outcome[name] = f"exception {reply[8]} on FC 0x{reply[7] & 0x7F:02X}"
        elif reply == b"":
            outcome[name] = "closed"
        else:
            # stayed silent: then it must still serve a good request on the same connection
            assert _good_read(server.port, s)[0] == 4242, name
            outcome[name] = "silent, then served"
        s.close()
    assert outcome["unknown function code"] == "exception 1 on FC 0x63"
    assert outcome["over-long read (count 200)"] == "exception 3 on FC 0x04"
    assert outcome["short MBAP header"] == "closed"
    assert outcome["protocol id not Modbus"] == "closed"
    # the server still serves the connection that was open all along, and new ones
    assert _good_read(server.port, bystander)[0] == 4242
    assert _good_read(server.port)[-1] == 4242
    bystander.close()


def test_valid_flags_clear_when_the_feed_stalls() -> None:
    pub = _start(stale_ms=100)

    async def status() -> int:
        c = AsyncModbusTcpClient("127.0.0.1", port=pub.port, timeout=5)
        await c.connect()
        try:
            rr = await c.read_input_registers(0, count=N_INPUT, device_id=UNIT)
            assert not rr.isError()
            return rr.registers[1]
        finally:
            c.close()

    try:
        pub.box.publish(SNAP)
        fresh = asyncio.run(status())
        time.sleep(0.3)  # the feed stalls
        stalled = asyncio.run(status())
        pub.box.publish(Snapshot(sequence=4243, pose_valid=True))
        recovered = asyncio.run(status())
    finally:
        pub.stop()
    # on a loaded machine the first read may already be late; the stalled one never may be fresh
    assert fresh & 0x02 or fresh & 0x80
    assert stalled & 0x80 and not stalled & 0x3F
    assert recovered & 0x02 and not recovered & 0x80


def test_wrong_unit_id_busy_port_and_stop_closing_connections() -> None:
    pub = _start(stale_ms=600_000)
    try:
        async def read_unit(unit: int) -> int | None:
            c = AsyncModbusTcpClient("127.0.0.1", port=pub.port, timeout=5, retries=0)
            await c.connect()
            try:
                rr = await c.read_input_registers(0, count=2, device_id=unit)
                return getattr(rr, "exception_code", None) if rr.isError() else None
            finally:
                c.close()

        assert asyncio.run(read_unit(UNIT)) is None
        assert asyncio.run(read_unit(7)) == 0x0B  # gateway target failed to respond
        busy = ModbusPublisher(ModbusSettings(host="127.0.0.1", port=pub.port), pub.box, pub.commands)
        with pytest.raises(OSError):
            busy.start()
        busy.stop()
        client = socket.create_connection(("127.0.0.1", pub.port), timeout=10)
        _good_read(pub.port, client)  # the server has accepted it
    finally:
        pub.stop()
        pub.stop()  # idempotent
    assert _answer(client, timeout_s=5.0) == b""  # stop() closed the open connection too
    client.close()
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", pub.port), timeout=2)
