"""Living under systemd: the notify protocol, the watchdog, journal logging, signals.

The unit (packaging/palletd.service) is ``Type=notify`` with ``WatchdogSec=``:
systemd considers palletd started only when it says ``READY=1`` (the camera
delivers and the fieldbus listens, so "active" means "serving poses"), and
restarts it when ``WATCHDOG=1`` stops arriving. The watchdog is fed only while
frames are being processed, never by a timer on its own: a timer thread would
keep a service with a hung camera or a wedged loop looking healthy forever.

Everything here is a no-op outside systemd (no ``NOTIFY_SOCKET``), so
``palletd run`` behaves the same from a shell, in tests and on the vehicle,
and a failure to notify is logged, never raised: losing the status line must
not take the perception loop down with it.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping
from types import FrameType
from typing import Any

log = logging.getLogger("palletd.service")

SYSLOG_IDENTIFIER = "palletd"
STDERR_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
# The journal stamps time, priority and identifier itself.
JOURNAL_FORMAT = "%(name)s: %(message)s"


def watchdog_interval_s(environ: Mapping[str, str] | None = None) -> float | None:
    """The watchdog interval systemd expects pings within, or None when it is off.

    The same rules as ``sd_watchdog_enabled(3)`` (systemd-python does not wrap
    it): ``WATCHDOG_USEC`` set and positive, and ``WATCHDOG_PID``, when set,
    naming this process, because a child that inherited the environment must
    not feed its parent's watchdog.
    """
    env = os.environ if environ is None else environ
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    if usec <= 0:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid:
        try:
            if int(pid) != os.getpid():
                return None
        except ValueError:
            return None
    return usec / 1_000_000


def format_status(state: str, fps: float | None = None, reason: str | None = None) -> str:
    """The one-line ``STATUS=`` text ``systemctl status palletd`` shows: state, fps, last reason."""
    parts = [state]
    if fps is not None:
        parts.append(f"{fps:.1f} fps")
    if reason:
        parts.append(f"last: {reason}")
    return ", ".join(parts)


class ServiceNotifier:
    """``sd_notify(3)`` for palletd: READY, WATCHDOG (gated on frames), STATUS, STOPPING.

    The loop calls :meth:`frame_processed` for every processed frame (cheap: one
    clock read) and :meth:`tick` on every turn, including turns without a frame.
    :meth:`tick` sends ``WATCHDOG=1`` at most every half watchdog interval, as
    ``sd_watchdog_enabled(3)`` recommends, and only if a frame was processed
    within the last ``max_frame_age_s`` (default: the whole watchdog interval).
    So after the last frame systemd sees at most ``max_frame_age_s`` + half an
    interval of pings and then kills the service one interval later: with
    ``WatchdogSec=5`` a stall is restarted within about 10 s.

    Because :meth:`tick` runs on the loop's own thread, a loop stuck inside
    ``process()`` stops ticking and is caught too, not only a silent camera.
    """

    def __init__(self, environ: Mapping[str, str] | None = None,
                 max_frame_age_s: float | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        env = os.environ if environ is None else environ
        self.enabled = bool(env.get("NOTIFY_SOCKET"))
        self.watchdog_s = watchdog_interval_s(env) if self.enabled else None
        self.max_frame_age_s = max_frame_age_s if max_frame_age_s is not None else self.watchdog_s
        self._clock = clock
        self._last_frame_s: float | None = None
        self._last_ping_s: float | None = None
        self._ready_sent = False
        self._failed_once = False
        self._lock = threading.Lock()

    # -- the protocol -------------------------------------------------------------------------------------------

    def notify(self, *assignments: str) -> bool:
        """Send ``assignments`` (``"KEY=value"``) as one datagram; True if it was sent.

        One datagram, so that ``READY=1`` and its first ``STATUS=`` arrive together.
        Never raises: an error is logged once and the service goes on.
        """
        if not self.enabled or not assignments:
            return False
        try:
            from systemd import daemon
        except ImportError:  # systemd-python is a Linux-only dependency
            self.enabled = False
            return False
        try:
            return bool(daemon.notify("\n".join(assignments)))
        except OSError as exc:
            if not self._failed_once:
                log.warning("sd_notify to %s failed: %s", os.environ.get("NOTIFY_SOCKET"), exc)
                self._failed_once = True
            return False

    def ready(self, status: str | None = None) -> bool:
        """``READY=1`` (once): the source delivers and the fieldbus listens; systemd's start job ends here.

        It also counts as a processed frame, so the watchdog's first ping does
        not depend on the loop having produced a result yet.
        """
        with self._lock:
            if self._ready_sent:
                return False
            self._ready_sent = True
            self._last_frame_s = self._clock()
        return self.notify("READY=1", *([f"STATUS={_one_line(status)}"] if status else []))

    def status(self, text: str) -> bool:
        """``STATUS=text`` (one line; newlines would start a new assignment)."""
        return self.notify(f"STATUS={_one_line(text)}")

    def watchdog(self) -> bool:
        """``WATCHDOG=1`` unconditionally; the loop should call :meth:`tick` instead."""
        with self._lock:
            self._last_ping_s = self._clock()
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        """``STOPPING=1``: shutdown started, so systemd shows "deactivating" rather than a crash."""
        return self.notify("STOPPING=1", *([f"STATUS={_one_line(status)}"] if status else []))

    # -- the watchdog gate --------------------------------------------------------------------------------------

    def frame_processed(self) -> None:
        """Record that a frame made it through the loop (call once per processed frame)."""
        self._last_frame_s = self._clock()

    def frames_flowing(self, now_s: float | None = None) -> bool:
        """Whether a frame was processed within ``max_frame_age_s``."""
        if self._last_frame_s is None or self.max_frame_age_s is None:
            return False
        now = self._clock() if now_s is None else now_s
        return now - self._last_frame_s <= self.max_frame_age_s

    def tick(self) -> bool:
        """Send ``WATCHDOG=1`` if half an interval passed since the last ping and frames flow.

        Returns True when a ping was sent. Cheap enough to call on every loop turn.
        """
        if self.watchdog_s is None:
            return False
        now = self._clock()
        with self._lock:
            if self._last_ping_s is not None and now - self._last_ping_s < self.watchdog_s / 2:
                return False
            if not self.frames_flowing(now):
                return False
            self._last_ping_s = now
        return self.notify("WATCHDOG=1")


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


# -- logging --------------------------------------------------------------------------------------------------------

def running_under_systemd(environ: Mapping[str, str] | None = None) -> bool:
    """True when systemd started this process: its stderr is the journal (``JOURNAL_STREAM``) or it is a unit.

    ``INVOCATION_ID`` is set by systemd for every unit it runs, ``JOURNAL_STREAM``
    when stdout/stderr are connected to the journal.
    """
    env = os.environ if environ is None else environ
    return bool(env.get("JOURNAL_STREAM") or env.get("INVOCATION_ID"))


def setup_logging(level: int | str = logging.INFO,
                  environ: Mapping[str, str] | None = None) -> logging.Handler:
    """Route the root logger to the journal under systemd, to stderr otherwise; returns the handler.

    Under systemd a ``JournalHandler`` keeps priority, logger name, code
    location and exception text as structured journal fields
    (``journalctl -u palletd -p warning``, ``journalctl SYSLOG_IDENTIFIER=palletd``),
    which plain stderr lines would lose. Earlier root handlers are replaced, so
    calling it after the CLI's ``basicConfig`` does not print everything twice.
    """
    if isinstance(level, str):
        level = logging.getLevelName(level.upper())
        if not isinstance(level, int):
            raise ValueError(f"unknown log level {level!r}")
    handler: logging.Handler | None = None
    if running_under_systemd(environ):
        try:
            from systemd.journal import JournalHandler

            handler = JournalHandler(SYSLOG_IDENTIFIER=SYSLOG_IDENTIFIER)
            handler.setFormatter(logging.Formatter(JOURNAL_FORMAT))
        except ImportError:
            handler = None
    if handler is None:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter(STDERR_FORMAT))
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level)
    return handler


# -- signals --------------------------------------------------------------------------------------------------------

class ShutdownSignals:
    """SIGTERM/SIGINT → ``on_shutdown()``, run once on its own thread; a second signal exits at once.

    The callback runs on a fresh (non-daemon) thread rather than inside the
    signal handler: a handler interrupts the main thread anywhere, possibly
    while it holds the very lock the callback needs (the snapshot the buses
    serve), which would deadlock. The thread starts within microseconds, so the
    callback's "clear the valid flags first, then close" still happens well
    inside the 1 s budget; ``done`` is set when it returns. A second signal
    (an impatient Ctrl-C, or systemd's ``TimeoutStopSec`` running out) ends
    the process with ``os._exit(128 + signum)``.
    """

    def __init__(self, on_shutdown: Callable[[int], Any],
                 signals: tuple[signal.Signals, ...] = (signal.SIGTERM, signal.SIGINT)) -> None:
        self._on_shutdown = on_shutdown
        self.signals = signals
        self.requested = threading.Event()
        self.done = threading.Event()
        self.signum: int | None = None
        self._previous: dict[signal.Signals, Any] = {}
        self._thread: threading.Thread | None = None

    def install(self) -> ShutdownSignals:
        """Install the handlers (main thread only, as Python requires); returns self."""
        for sig in self.signals:
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def restore(self) -> None:
        """Put the previous handlers back (tests; a second loop in one process)."""
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous.clear()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait for the callback to finish; True if it did."""
        return self.done.wait(timeout_s)

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.requested.is_set():
            os._exit(128 + signum)
        self.signum = signum
        self.requested.set()
        self._thread = threading.Thread(target=self._run, args=(signum,), name="shutdown")
        self._thread.start()

    def _run(self, signum: int) -> None:
        try:
            log.info("%s: shutting down", signal.Signals(signum).name)
            self._on_shutdown(signum)
        except Exception:
            log.exception("shutdown callback failed")
        finally:
            self.done.set()


def install_shutdown_handlers(on_shutdown: Callable[[int], Any]) -> ShutdownSignals:
    """Call ``on_shutdown(signum)`` once on SIGTERM or SIGINT; see :class:`ShutdownSignals`."""
    return ShutdownSignals(on_shutdown).install()
