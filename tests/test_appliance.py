"""The appliance as systemd runs it: a real process, read by mbpoll, told off by signals.

Every test starts ``palletd run`` as a subprocess on the simulated D415 with
the Modbus server on a free loopback port and ``NOTIFY_SOCKET`` pointing at a
real unix datagram socket, exactly as systemd would.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from fieldbus.schema import COMMANDS_BY_NAME, PUBLISHED_BY_NAME, STATUS_BITS, input_register_count
from tests.mbpoll import UNIT, mbpoll, mbpoll_missing

PALLETD = [sys.executable, "-m", "appliance.cli"]
BIT = {b.name: 1 << b.bit for b in STATUS_BITS}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_config(path: Path, port: int, scenario: str = "still", seed: int = 3, extra: str = "") -> Path:
    path.write_text(f"""
[source]
kind = "simulator"
scenario = "{scenario}"
seed = {seed}
realtime = true
frame_timeout_ms = 300

[mount]
x_mm = 250.0

[modbus]
enabled = true
host = "127.0.0.1"
port = {port}
unit_id = {UNIT}

[service]
status_interval_s = 0.5
{extra}
""")
    return path


class Notify:
    """A systemd-style notification socket."""

    def __init__(self, path: Path) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.path = path
        self.messages: list[str] = []

    def wait_for(self, text: str, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if any(text in m for m in self.messages):
                return True
            self.sock.settimeout(max(0.01, end - time.monotonic()))
            try:
                self.messages.append(self.sock.recv(4096).decode())
            except TimeoutError:
                break
        return any(text in m for m in self.messages)


@pytest.fixture
def appliance(tmp_path: Path) -> Iterator[tuple[subprocess.Popen, int, Notify, Path]]:
    port = free_port()
    cfg = write_config(tmp_path / "palletd.toml", port)
    notify = Notify(tmp_path / "notify")
    env = {**os.environ, "NOTIFY_SOCKET": str(notify.path), "WATCHDOG_USEC": "1000000",
           "WATCHDOG_PID": "", "PYTHONUNBUFFERED": "1"}
    env.pop("WATCHDOG_PID")
    proc = subprocess.Popen([*PALLETD, "run", "--config", str(cfg)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        assert notify.wait_for("READY=1", 60.0), "the appliance never said READY=1"
        yield proc, port, notify, cfg
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)


def read_inputs(port: int) -> dict[int, int]:
    rc, out, values = mbpoll(port, "-t", "3", "-r", "0", "-c", str(input_register_count()))
    assert rc == 0, out
    return values


def int32(regs: dict[int, int], name: str) -> float:
    p = PUBLISHED_BY_NAME[name]
    a = p.registers[0]
    raw = (regs[a] << 16) | regs[a + 1]
    if p.type == "int32" and raw >= 1 << 31:
        raw -= 1 << 32
    return raw * p.scale


def wait_until(pred, timeout_s: float, every_s: float = 0.2):  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = pred()
        if value:
            return value
        time.sleep(every_s)
    return pred()


@mbpoll_missing
def test_mbpoll_reads_the_same_frame_as_replay(appliance, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    _, port, _, cfg = appliance
    status = PUBLISHED_BY_NAME["status"].registers[0]
    regs = wait_until(lambda: (r := read_inputs(port)) and r[status] & BIT["tracked_valid"] and r, 30.0)
    assert regs, "no confirmed track on the still scene"
    seq = PUBLISHED_BY_NAME["sequence"].registers
    assert regs[seq[0]] == regs[seq[1]], "one block read mixed two frames"
    assert regs[status] & BIT["camera_ok"] and regs[status] & BIT["pose_valid"]
    ts = PUBLISHED_BY_NAME["timestamp"].registers[0]
    frame = round(((regs[ts] << 16) | regs[ts + 1]) * 30.0 / 1000.0)
    # the same frames, offline: the recording of this scenario and seed through palletd replay
    rec = tmp_path / "rec"
    subprocess.run([*PALLETD, "sim", "--scenario", "still", "--seed", "3", "--frames", str(frame + 1),
                    "--out", str(rec)], check=True, capture_output=True, timeout=120)
    out = subprocess.run([*PALLETD, "replay", str(rec), "--config", str(cfg)], check=True, capture_output=True,
                         text=True, timeout=300).stdout.splitlines()
    line = json.loads(out[frame])
    assert line["flags"]["tracked_valid"]
    # frames the live loop dropped change the tracker's history a little, never more than a few mm
    assert int32(regs, "x") == pytest.approx(line["vehicle"]["x_mm"], abs=3.0)
    assert int32(regs, "y") == pytest.approx(line["vehicle"]["y_mm"], abs=3.0)
    assert int32(regs, "z") == pytest.approx(line["vehicle"]["z_mm"], abs=3.0)


@mbpoll_missing
def test_commands_from_mbpoll_take_effect_and_illegal_writes_are_refused(appliance) -> None:  # type: ignore[no-untyped-def]
    proc, port, _, _ = appliance
    status = PUBLISHED_BY_NAME["status"].registers[0]
    assert wait_until(lambda: read_inputs(port)[status] & BIT["tracked_valid"], 30.0)
    enabled = COMMANDS_BY_NAME["enabled"].register
    rc, out, _ = mbpoll(port, "-t", "4", "-r", str(enabled), write=(0,))
    assert rc == 0, out
    regs = wait_until(lambda: (r := read_inputs(port)) and not r[status] & BIT["pose_valid"] and r, 5.0)
    assert regs and not regs[status] & (BIT["tracked_valid"] | BIT["alpha_valid"] | BIT["beta_valid"])
    assert regs[status] & BIT["camera_ok"], "disabled is not a camera fault"
    tol = COMMANDS_BY_NAME["tolerance_mm"]
    before = mbpoll(port, "-t", "4", "-r", str(tol.register), "-c", "1")[2][tol.register]
    rc, out, _ = mbpoll(port, "-t", "4", "-r", str(tol.register), write=(0,))
    assert rc != 0 and re.search(r"[Ii]llegal data value", out), out
    assert mbpoll(port, "-t", "4", "-r", str(tol.register), "-c", "1")[2][tol.register] == before
    rc, out, _ = mbpoll(port, "-t", "4", "-r", str(enabled), write=(1,))
    assert rc == 0, out
    assert wait_until(lambda: read_inputs(port)[status] & BIT["tracked_valid"], 10.0)
    assert proc.poll() is None


def test_watchdog_status_and_sigterm_clear_the_flags_first(appliance) -> None:  # type: ignore[no-untyped-def]
    from pymodbus.client import ModbusTcpClient
    proc, port, notify, _ = appliance
    assert notify.wait_for("WATCHDOG=1", 5.0)
    assert notify.wait_for("STATUS=", 5.0)
    status = PUBLISHED_BY_NAME["status"].registers[0]
    client = ModbusTcpClient("127.0.0.1", port=port, timeout=1)
    assert client.connect()
    assert wait_until(lambda: client.read_input_registers(status, count=1, device_id=UNIT).registers[0]
                      & BIT["tracked_valid"], 30.0)
    last = None
    proc.send_signal(signal.SIGTERM)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 3.0:
        try:
            rr = client.read_input_registers(status, count=1, device_id=UNIT)
        except Exception:
            break
        if rr.isError():
            break
        last = rr.registers[0]
        time.sleep(0.005)
    client.close()
    rc = proc.wait(5)
    elapsed = time.monotonic() - t0
    assert rc == 0
    assert elapsed < 1.0 + 0.5, f"shutdown took {elapsed:.2f} s"
    assert last is not None and not last & (BIT["pose_valid"] | BIT["tracked_valid"] | BIT["alpha_valid"]
                                            | BIT["beta_valid"]), f"last status read before close: {last:#x}"
    assert notify.wait_for("STOPPING=1", 2.0)


def test_a_taken_port_is_a_clear_error_with_its_own_exit_code(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        cfg = write_config(tmp_path / "p.toml", port)
        proc = subprocess.run([*PALLETD, "run", "--config", str(cfg)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 4
    assert f"127.0.0.1:{port}" in proc.stderr


def test_a_bad_config_refuses_to_start_naming_key_and_line(tmp_path: Path) -> None:
    cfg = write_config(tmp_path / "bad.toml", free_port(), extra="\n[estimator]\nslice_step_mm = -3\n")
    proc = subprocess.run([*PALLETD, "run", "--config", str(cfg)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    lineno = cfg.read_text().splitlines().index("slice_step_mm = -3") + 1
    assert f"bad.toml:{lineno}: estimator.slice_step_mm" in proc.stderr
