"""The systemd notify protocol on a real unix datagram socket, the watchdog gate, logging and signals.

``NOTIFY_SOCKET`` points at a socket these tests bind themselves, so the bytes
checked are exactly what libsystemd (through systemd-python) sends to PID 1.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from appliance import service
from appliance.service import ServiceNotifier, format_status, setup_logging, watchdog_interval_s

pytest.importorskip("systemd.daemon", reason="systemd-python is not installed")


@pytest.fixture
def notify_socket(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[socket.socket]:
    """A bound AF_UNIX/SOCK_DGRAM socket, with NOTIFY_SOCKET naming it (as systemd sets it)."""
    path = tmp_path / "notify"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(2.0)
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    yield sock
    sock.close()


def received(sock: socket.socket) -> list[str]:
    """Every datagram waiting on ``sock``, decoded, without blocking once the queue is empty."""
    out = []
    sock.setblocking(False)
    try:
        while True:
            out.append(sock.recv(4096).decode())
    except BlockingIOError:
        pass
    finally:
        sock.settimeout(2.0)
    return out


def test_ready_status_watchdog_stopping_payloads(notify_socket: socket.socket) -> None:
    n = ServiceNotifier()
    assert n.enabled
    assert n.ready()
    assert notify_socket.recv(4096) == b"READY=1"
    assert n.status("running, 29.9 fps, last: ok")
    assert notify_socket.recv(4096) == b"STATUS=running, 29.9 fps, last: ok"
    assert n.watchdog()
    assert notify_socket.recv(4096) == b"WATCHDOG=1"
    assert n.stopping()
    assert notify_socket.recv(4096) == b"STOPPING=1"
    assert received(notify_socket) == []


def test_ready_once_with_status_in_the_same_datagram(notify_socket: socket.socket) -> None:
    n = ServiceNotifier()
    assert n.ready(status="running")
    assert not n.ready(status="running")  # systemd needs it once; a second start-up path must not resend
    assert received(notify_socket) == ["READY=1\nSTATUS=running"]


def test_status_is_one_line(notify_socket: socket.socket) -> None:
    """A newline would start a new assignment: ``STATUS=a\\nREADY=1`` must never be sent by accident."""
    ServiceNotifier().status("camera lost\nREADY=1")
    assert received(notify_socket) == ["STATUS=camera lost READY=1"]


def test_stopping_with_status(notify_socket: socket.socket) -> None:
    ServiceNotifier().stopping("stopping: SIGTERM")
    assert received(notify_socket) == ["STOPPING=1\nSTATUS=stopping: SIGTERM"]


def test_abstract_namespace_socket(monkeypatch: pytest.MonkeyPatch) -> None:
    """``NOTIFY_SOCKET=@name`` is Linux's abstract namespace (libsystemd maps '@' to a leading NUL)."""
    name = f"palletd-test-{os.getpid()}-{time.monotonic_ns()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    try:
        assert ServiceNotifier().ready()
        assert sock.recv(4096) == b"READY=1"
    finally:
        sock.close()


def test_no_notify_socket_is_a_no_op(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    monkeypatch.setenv("WATCHDOG_USEC", "200000")
    n = ServiceNotifier()
    assert not n.enabled
    assert n.watchdog_s is None
    n.frame_processed()
    assert not n.ready()
    assert not n.status("x")
    assert not n.watchdog()
    assert not n.tick()
    assert not n.stopping()


def test_a_vanished_socket_is_logged_not_raised(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                caplog: pytest.LogCaptureFixture) -> None:
    """systemd gone (or the socket path stale) must not take the perception loop down."""
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "nobody-listens"))
    n = ServiceNotifier()
    with caplog.at_level(logging.WARNING, logger="palletd.service"):
        assert not n.status("a")
        assert not n.status("b")
    assert len([r for r in caplog.records if "sd_notify" in r.message]) == 1


def test_watchdog_interval_from_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    assert watchdog_interval_s({"WATCHDOG_USEC": "5000000"}) == 5.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": str(os.getpid())}) == 5.0
    # Inherited by a child: not ours to feed.
    assert watchdog_interval_s({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": str(os.getpid() + 1)}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "0"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "soon"}) is None
    assert watchdog_interval_s({}) is None


def test_tick_pings_only_while_frames_flow(notify_socket: socket.socket, monkeypatch: pytest.MonkeyPatch) -> None:
    """WATCHDOG_USEC=200 ms: pings while frames flow, at most every half interval; none after a stall."""
    monkeypatch.setenv("WATCHDOG_USEC", "200000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    n = ServiceNotifier()
    assert n.watchdog_s == pytest.approx(0.2)

    assert not n.tick()  # nothing processed yet: a service that never saw a frame is not alive
    assert received(notify_socket) == []

    # Frames flowing: ~0.6 s of frames at ~50 Hz, ticking every turn.
    sent = 0
    start = time.monotonic()
    while time.monotonic() - start < 0.6:
        n.frame_processed()
        sent += n.tick()
        time.sleep(0.02)
    pings = received(notify_socket)
    assert pings == ["WATCHDOG=1"] * sent
    assert 2 <= sent <= 7  # every 100 ms nominally; loose bounds, no tight timing

    # Stall: the loop still ticks but no frame arrives. After max_frame_age (200 ms) it must stop pinging.
    time.sleep(0.25)
    stalled = 0
    for _ in range(20):
        stalled += n.tick()
        time.sleep(0.02)
    assert stalled == 0
    assert received(notify_socket) == []

    # Frames again: pinging resumes.
    n.frame_processed()
    assert n.tick()
    assert received(notify_socket) == ["WATCHDOG=1"]


def test_tick_gate_with_a_fake_clock(notify_socket: socket.socket, monkeypatch: pytest.MonkeyPatch) -> None:
    """The same rules, exactly: half-interval spacing and the frame-age limit, on a clock the test drives."""
    monkeypatch.setenv("WATCHDOG_USEC", "5000000")
    now = [100.0]
    n = ServiceNotifier(clock=lambda: now[0])
    n.ready()
    assert n.tick()                      # ready counts as a frame
    now[0] += 2.4
    assert not n.tick()                  # < 2.5 s since the last ping
    now[0] += 0.2
    assert n.tick()                      # 2.6 s: due, and the ready "frame" is 2.6 s old (< 5 s)
    now[0] += 2.6
    assert not n.tick()                  # 5.2 s without a frame: hung, let systemd restart it
    n.frame_processed()
    assert n.tick()
    assert received(notify_socket) == ["READY=1", "WATCHDOG=1", "WATCHDOG=1", "WATCHDOG=1"]


def test_tick_without_watchdog_configured(notify_socket: socket.socket) -> None:
    n = ServiceNotifier()
    n.frame_processed()
    assert n.watchdog_s is None
    assert not n.tick()
    assert received(notify_socket) == []


def test_format_status() -> None:
    assert format_status("running", 29.94, "pallet accepted") == "running, 29.9 fps, last: pallet accepted"
    assert format_status("waiting for camera") == "waiting for camera"


@pytest.fixture
def root_logger() -> Iterator[logging.Logger]:
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield root
    for h in list(root.handlers):
        root.removeHandler(h)
    for h in handlers:
        root.addHandler(h)
    root.setLevel(level)


def test_setup_logging_journal_under_systemd(monkeypatch: pytest.MonkeyPatch, root_logger: logging.Logger) -> None:
    from systemd.journal import JournalHandler

    monkeypatch.setenv("JOURNAL_STREAM", "8:12345")
    handler = setup_logging("debug")
    assert isinstance(handler, JournalHandler)
    assert root_logger.handlers == [handler]
    assert root_logger.level == logging.DEBUG


def test_setup_logging_journal_for_a_unit_without_journal_stream(monkeypatch: pytest.MonkeyPatch,
                                                                 root_logger: logging.Logger) -> None:
    from systemd.journal import JournalHandler

    monkeypatch.delenv("JOURNAL_STREAM", raising=False)
    monkeypatch.setenv("INVOCATION_ID", "0123456789abcdef0123456789abcdef")
    assert isinstance(setup_logging(logging.INFO), JournalHandler)


def test_setup_logging_stderr_otherwise(monkeypatch: pytest.MonkeyPatch, root_logger: logging.Logger) -> None:
    from systemd.journal import JournalHandler

    monkeypatch.delenv("JOURNAL_STREAM", raising=False)
    monkeypatch.delenv("INVOCATION_ID", raising=False)
    handler = setup_logging("warning")
    assert type(handler) is logging.StreamHandler
    assert not isinstance(handler, JournalHandler)
    assert root_logger.handlers == [handler]
    assert root_logger.level == logging.WARNING
    with pytest.raises(ValueError):
        setup_logging("loud")


def test_sigterm_runs_the_shutdown_callback_once_off_the_handler() -> None:
    calls: list[tuple[int, str]] = []
    shutdown = service.install_shutdown_handlers(lambda signum: calls.append((signum, threading.current_thread().name)))
    try:
        os.kill(os.getpid(), signal.SIGTERM)
        assert shutdown.wait(2.0)
        assert shutdown.requested.is_set()
        assert shutdown.signum == signal.SIGTERM
        assert calls == [(signal.SIGTERM, "shutdown")]
    finally:
        shutdown.restore()
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_sigint_is_handled_too_and_callback_errors_are_contained(caplog: pytest.LogCaptureFixture) -> None:
    def boom(signum: int) -> None:
        raise RuntimeError("bus already closed")

    previous = signal.getsignal(signal.SIGINT)
    shutdown = service.ShutdownSignals(boom).install()
    try:
        with caplog.at_level(logging.ERROR, logger="palletd.service"):
            os.kill(os.getpid(), signal.SIGINT)
            assert shutdown.wait(2.0)
        assert shutdown.signum == signal.SIGINT
        assert any("shutdown callback failed" in r.message for r in caplog.records)
    finally:
        shutdown.restore()
    assert signal.getsignal(signal.SIGINT) is previous
