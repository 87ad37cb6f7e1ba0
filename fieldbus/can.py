"""CAN publisher: cyclic status/pose/angles/measure/pocket frames, PLC command frames in.

One thread owns the bus: every ``period_ms`` it encodes all transmitted
messages from one Snapshot (so every frame of a cycle carries the same frame
tag), and between cycles it waits in ``bus.recv`` for command frames. The
perception loop only publishes into the SnapshotBox, so a dead, unplugged or
bus-off CAN controller can slow nothing but this thread.

Faults: a failed open, a send that raises, or a bus-off error frame closes
the bus and reopens it after a backoff doubling from 0.1 s to 5 s (counted
in :class:`CanStats`), so a disconnected bus neither spins a core nor floods
the log. The same code runs on ``socketcan`` in production and on python-can's
``virtual`` interface in the tests.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import can

from appliance.settings import CanSettings
from appliance.snapshot import SnapshotBox
from fieldbus.commands import CommandBox, CommandRefusedError
from fieldbus.encode import can_counter, check_can_crc, command_raw_from_can, encode_can, is_stale, published_values
from fieldbus.schema import CAN_DLC, CAN_MESSAGES, CanMessage, check_base_id

log = logging.getLogger("palletd.can")

_CAN_ERR_BUSOFF = 0x40  # SocketCAN error class bit in the error frame's identifier
_BACKOFF_MIN_S = 0.1
_BACKOFF_MAX_S = 5.0
_MAX_TX_FAILURES = 5  # consecutive failed sends before the bus is reopened


@dataclass
class CanStats:
    """Counters for the status line and the tests (written by the publisher thread only)."""

    cycles: int = 0
    tx_frames: int = 0
    tx_errors: int = 0
    rx_accepted: int = 0
    rx_bad_crc: int = 0
    rx_bad_counter: int = 0
    rx_refused: int = 0
    bus_errors: int = 0
    opens: int = 0
    last_error: str = ""


class CanPublisher:
    """Publishes the latest Snapshot on CAN and feeds command frames into ``commands``.

    ``bus_factory`` opens the bus; by default ``can.Bus`` with the settings'
    interface, channel and bitrate and a receive filter for the command
    identifiers.
    """

    def __init__(self, settings: CanSettings, box: SnapshotBox, commands: CommandBox,
                 stale_ms: float | None = None, bus_factory: Callable[[], can.BusABC] | None = None) -> None:
        self.settings = settings
        self.box = box
        self.commands = commands
        self._stale_s = (settings.stale_ms if stale_ms is None else stale_ms) / 1000.0
        self._period_s = settings.period_ms / 1000.0
        self._tx = [m for m in CAN_MESSAGES if m.direction == "tx"]
        self._rx = {settings.base_id + m.offset: m for m in CAN_MESSAGES if m.direction == "rx"}
        check_base_id(settings.base_id)
        self._bus_factory = bus_factory or self._open_default
        self._bus: can.BusABC | None = None
        self._counter = 0
        self._rx_counter: dict[int, int] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.stats = CanStats()

    def _open_default(self) -> can.BusABC:
        filters = [{"can_id": cid, "can_mask": 0x7FF, "extended": False} for cid in sorted(self._rx)]
        return can.Bus(interface=self.settings.interface, channel=self.settings.channel,
                       bitrate=self.settings.bitrate, can_filters=filters)

    # --- life cycle ---------------------------------------------------------------------------

    def start(self) -> None:
        """Start the publisher thread; returns at once (the bus is opened in the thread)."""
        if self._thread is not None:
            raise RuntimeError("CanPublisher already started")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="palletd-can", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the thread and close the bus; safe to call twice or before start."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # --- the thread ---------------------------------------------------------------------------

    def _run(self) -> None:
        backoff = _BACKOFF_MIN_S
        try:
            while not self._stop.is_set():
                if self._bus is None and not self._open():
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2, _BACKOFF_MAX_S)
                    continue
                if self._serve():
                    backoff = _BACKOFF_MIN_S
                else:
                    self._close()
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2, _BACKOFF_MAX_S)
        finally:
            self._close()

    def _open(self) -> bool:
        try:
            self._bus = self._bus_factory()
        except (can.CanError, OSError, ValueError) as exc:
            self._fault(f"cannot open CAN {self.settings.interface}/{self.settings.channel}: {exc}")
            return False
        self.stats.opens += 1
        self._rx_counter.clear()
        log.info("CAN %s/%s open", self.settings.interface, self.settings.channel)
        return True

    def _close(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except (can.CanError, OSError) as exc:
                log.debug("CAN shutdown: %s", exc)

    def _fault(self, text: str) -> None:
        self.stats.bus_errors += 1
        if text != self.stats.last_error:  # log each new problem once, not every backoff round
            log.warning("%s", text)
        self.stats.last_error = text

    def _serve(self) -> bool:
        """Transmit every period and receive in between; False when the bus must be reopened."""
        bus = self._bus
        assert bus is not None
        next_tx = time.monotonic()
        failures = 0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_tx:
                if self._cycle(bus):
                    failures = 0
                else:
                    failures += 1
                    if failures >= _MAX_TX_FAILURES:
                        self._fault(f"CAN send failing: {self.stats.last_error}")
                        return False
                next_tx += self._period_s
                if next_tx < now:  # late (loaded machine): skip missed cycles, never burst
                    next_tx = now + self._period_s
            try:
                msg = bus.recv(timeout=max(0.0, next_tx - time.monotonic()))
            except (can.CanError, OSError) as exc:
                self._fault(f"CAN receive failed: {exc}")
                return False
            if msg is not None and not self._receive(msg):
                return False
        return True

    def _cycle(self, bus: can.BusABC) -> bool:
        """Send one frame of every transmitted message, all from the same snapshot."""
        snap = self.box.latest()
        stale = is_stale(snap, time.monotonic(), self._stale_s)
        values = published_values(snap, stale)
        counter = self._counter
        self._counter = (counter + 1) & 0x0F
        self.stats.cycles += 1
        ok = True
        for m in self._tx:
            data = encode_can(m, values, counter, snap.sequence)
            frame = can.Message(arbitration_id=self.settings.base_id + m.offset, data=data, is_extended_id=False)
            try:
                bus.send(frame, timeout=self._period_s)
                self.stats.tx_frames += 1
            except (can.CanError, OSError) as exc:
                self.stats.tx_errors += 1
                self.stats.last_error = f"send {m.name}: {exc}"
                ok = False
                break  # the bus is not taking frames; try again next cycle
        return ok

    def _receive(self, msg: can.Message) -> bool:
        """Handle one received frame; False when it reports bus-off."""
        if msg.is_error_frame:
            if msg.arbitration_id & _CAN_ERR_BUSOFF:
                self._fault("CAN bus-off")
                return False
            return True
        if msg.is_extended_id or msg.is_remote_frame:
            return True
        message = self._rx.get(msg.arbitration_id)
        if message is None:
            return True
        self._command(message, bytes(msg.data))
        return True

    def _command(self, message: CanMessage, data: bytes) -> None:
        """E2E-check and apply one PLC frame: a bad CRC or a repeated counter is dropped and counted."""
        if len(data) != CAN_DLC or not check_can_crc(message, data):
            self.stats.rx_bad_crc += 1
            return
        counter = can_counter(data)
        cid = self.settings.base_id + message.offset
        if self._rx_counter.get(cid) == counter:
            self.stats.rx_bad_counter += 1  # the PLC repeated a frame: its application stalled
            return
        self._rx_counter[cid] = counter
        try:
            self.commands.apply("can", command_raw_from_can(message, data))
        except CommandRefusedError as exc:
            self.stats.rx_refused += 1
            log.info("CAN %s refused: %s", message.name, exc)
            return
        self.stats.rx_accepted += 1
