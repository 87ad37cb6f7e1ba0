"""The appliance as systemd runs it: one loop, fieldbus servers beside it.

:class:`Appliance` wires the parts together — source → pipeline → snapshot
box → Modbus/CAN — applies the PLC's commands between frames, tells systemd
how it is doing, and shuts down in the order a PLC needs: valid flags
cleared on the buses first, then the buses closed.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from appliance.config import configured_type_names, resolve_pallet_type
from appliance.config import pallet_type_names as config_type_names
from appliance.incidents import IncidentRecorder
from appliance.loop import PerceptionLoop
from appliance.pipeline import Pipeline
from appliance.service import ServiceNotifier, format_status
from appliance.settings import Settings
from appliance.snapshot import Snapshot, SnapshotBox
from appliance.tracking import Odometry
from drivers.base import DepthSource, Frame, StopReason
from fieldbus.commands import CommandBox, Commands
from fieldbus.schema import PALLET_TYPE_ALL

log = logging.getLogger("palletd.appliance")

#: odometry older than this is not used in the prediction
ODOMETRY_FRESH_S = 0.5
#: how long the buses keep serving the cleared flags before they close on shutdown
SHUTDOWN_FLUSH_S = 0.1

#: sources a failure is recovered from by reopening (a recording that ends just ends)
RECONNECTING_SOURCES = ("d415", "simulator")

EXIT_OK = 0
EXIT_CONFIG = 2          # systemd: RestartPreventExitStatus=2, a bad config is not retried
EXIT_SOURCE = 3
EXIT_FIELDBUS = 4        # port taken / bus unavailable: retried by systemd
EXIT_DIAGNOSTICS = 5     # [diagnostics] listen cannot be bound: retried by systemd


def pallet_type_names(settings: Settings) -> list[str]:
    """The pallet types a PLC can select by index: built-ins first, then the config's custom ones
    (:func:`appliance.config.pallet_type_names`)."""
    return config_type_names(settings.pallet)


class Appliance:
    """Owns the loop, the pipeline, the snapshot box, the command box, the publishers and the incident recorder.

    ``incident_dir``: where incident recordings go (:func:`appliance.incidents.incident_directory`, checked by
    ``palletd run`` first); None records none.
    """

    def __init__(self, settings: Settings, source: DepthSource, notifier: ServiceNotifier | None = None,
                 incident_dir: Path | None = None) -> None:
        self.settings = settings
        self.source = source
        self.notifier = notifier or ServiceNotifier()
        self.types = pallet_type_names(settings)
        self.pipeline = Pipeline(settings, resolve_pallet_type(settings.pallet))
        self.box = SnapshotBox()
        # Several types configured: the PLC's pallet_type reads "every configured type" until it names one.
        configured = configured_type_names(settings.pallet)
        type_index = self.types.index(configured[0]) if len(configured) == 1 else PALLET_TYPE_ALL
        self.commands = CommandBox(Commands.from_settings(settings.target, type_index), pallet_types=len(self.types))
        self._applied = self.commands.latest()
        self.publishers: list[Any] = []
        self.incidents: IncidentRecorder | None = None
        if incident_dir is not None:
            m = settings.mount
            # camera.json's mount: what a frame without its own was estimated at (none when fitted to the floor)
            mount = None if m.estimate_floor else self.pipeline.configured_mount
            self.incidents = IncidentRecorder.from_settings(
                incident_dir, settings.diagnostics, float(getattr(source, "fps", 0.0) or settings.source.fps), mount)
        self.diagnostics: Any = None         # the page's Feed while [diagnostics] listen is set (start_diagnostics)
        self._page: Any = None
        self.loop = PerceptionLoop(source, process=self._process, status=self._status,
                                   status_interval_s=settings.service.status_interval_s, on_stall=self._stalled,
                                   stall_after_s=settings.source.frame_timeout_ms / 1000.0, on_tick=self._tick,
                                   reconnect=settings.source.kind in RECONNECTING_SOURCES, on_fault=self._fault)
        self._ready_sent = False
        # shutdown vs. the loop: once closing, no frame may publish a valid snapshot again
        self._publish_lock = threading.Lock()
        self._closing = False

    # --- life cycle -------------------------------------------------------------------------------
    def start_fieldbus(self) -> None:
        """Start the enabled servers; raises OSError when a port is taken or a bus cannot be had."""
        if self.settings.modbus.enabled:
            from fieldbus.modbus import ModbusPublisher
            pub = ModbusPublisher(self.settings.modbus, self.box, self.commands)
            pub.start()
            self.publishers.append(pub)
        if self.settings.can.enabled:
            from fieldbus.can import CanPublisher
            can_pub = CanPublisher(self.settings.can, self.box, self.commands)
            can_pub.start()
            self.publishers.append(can_pub)

    def start_diagnostics(self, origins: Any = None) -> str | None:
        """Serve the read-only diagnostics page when ``[diagnostics] listen`` is set; returns its URL.

        Raises OSError (DiagnosticsUnavailable) when the address cannot be bound. ``origins``
        (:class:`appliance.diagnostics.ConfigOrigins`) says which line of which file set each value.
        """
        from appliance.config import parse_listen
        address = parse_listen(self.settings.diagnostics.listen)
        if address is None:
            return None
        from appliance.diagnostics import ConfigOrigins, DiagnosticsServer, Feed
        feed = Feed()
        page = DiagnosticsServer(*address, self.box, feed, self.loop.stats, self.settings,
                                 origins or ConfigOrigins(), self.types)
        page.start()
        self._page, self.diagnostics = page, feed
        self.pipeline.keep_slices = True     # the picture draws every searched slice's holes, as inspect does
        return page.url

    def run(self, max_frames: int | None = None) -> StopReason | None:
        return self.loop.run(max_frames=max_frames)

    def shutdown(self, reason: str = "stopping") -> None:
        """Clear the valid flags on the buses, give them a moment to serve that, then close."""
        self.notifier.stopping(format_status("stopping", reason=reason))
        self.loop.stop()
        with self._publish_lock:
            self._closing = True
            self.box.publish(self.box.latest().invalidated(reason))
        time.sleep(SHUTDOWN_FLUSH_S)
        for pub in self.publishers:
            pub.stop()
        self.publishers.clear()
        if self.incidents is not None:
            self.incidents.close()      # a write in progress gets up to 2 s, within TimeoutStopSec=5
        if self._page is not None:
            self._page.stop()
            self._page = None

    # --- per frame --------------------------------------------------------------------------------
    def _process(self, frame: Frame) -> dict[str, Any]:
        self._apply_commands()
        self.pipeline.fps = self.loop.stats.fps()
        result = None
        if self._applied.enabled and self._applied.mode != "pick":
            return self._process_putaway(frame)
        if self._applied.enabled:
            result = self.pipeline.process(frame)
            snap = result.snapshot
        else:
            self.pipeline.sequence += 1          # one counter for every published result, enabled or not
            snap = Snapshot(camera_ok=True, sequence=self.pipeline.sequence, frame=frame.frame_number,
                            timestamp_ms=frame.timestamp_ms, fps=self.pipeline.fps, reason="disabled")
        self._publish(snap)
        if self.incidents is not None:      # references only: the writer thread encodes (appliance.incidents)
            self.incidents.add(frame, result, self.pipeline.odometry)
        self.notifier.frame_processed()
        if self.diagnostics is not None:         # references only: the page's own thread draws and counts
            self.diagnostics.feed(frame, snap, result, self.pipeline.estimator, self._applied)
        if result is None:
            return {"reason": "disabled"}
        if not self._ready_sent and (not self.publishers or all(p.running for p in self.publishers)):
            self.notifier.ready(format_status("running", self.pipeline.fps))
            self._ready_sent = True
        m, s = result.measurement, result.snapshot
        out: dict[str, Any] = {"found": m.found, "accepted": m.accepted, "tracked": s.tracked_valid,
                               "reason": m.reason, "latency_ms": round(m.latency_ms, 1)}
        if s.tracked_valid:
            out.update(distance_mm=round(s.distance_mm), alpha_deg=round(s.alpha_deg, 2),
                       beta_deg=round(s.beta_deg, 2))
        return out

    def _process_putaway(self, frame: Frame) -> dict[str, Any]:
        """Modes rack and volume (issue 20): put-away instead of the pick chain; the buses get its registers."""
        r = self.pipeline.process_putaway(frame, self._applied.mode)
        snap = r.snapshot(self.pipeline.sequence, self.pipeline.fps)
        self._publish(snap)
        if self.incidents is not None:
            self.incidents.add(frame, None, self.pipeline.odometry)
        self.notifier.frame_processed()
        if self.diagnostics is not None:         # the page shows the frame and the snapshot; no pick result
            self.diagnostics.feed(frame, snap, None, self.pipeline.estimator, self._applied)
        out: dict[str, Any] = {"mode": r.mode, "beam": r.beam is not None, "reason": snap.reason,
                               "latency_ms": round(r.latency_ms, 1)}
        if r.beam is not None:
            out.update(beam_x_mm=round(r.beam.x_mm), beam_z_mm=round(r.beam.z_mm))
        return out

    def _publish(self, snap: Snapshot) -> None:
        with self._publish_lock:
            if not self._closing:
                self.box.publish(snap)

    def _apply_commands(self) -> None:
        """Act on what the PLC changed since the last frame (reset, type, target hints, odometry)."""
        new, old = self.commands.latest(), self._applied
        if new is not old:
            if new.reset_count != old.reset_count:
                log.info("reset requested by the PLC")
                self.pipeline.reset()
                self._disarm()
            if new.record_count != old.record_count:
                if self.incidents is None:
                    log.warning("incident recording requested by the PLC, but incidents are off "
                                "([diagnostics] incidents / incident_dir)")
                else:
                    self.incidents.trigger("record", "requested by the PLC")
            if new.pallet_type != old.pallet_type:
                self._select_type(new.pallet_type)
                self._disarm()
            if new.target != old.target:
                self.pipeline.set_target(new.target)
            if new.mode != old.mode:
                log.info("mode %s selected by the PLC", new.mode)
            self._apply_box(new)
            self._applied = new
        fresh = new.odometry_s > 0 and time.monotonic() - new.odometry_s <= ODOMETRY_FRESH_S
        self.pipeline.set_odometry(Odometry(new.speed_mm_s, new.yaw_rate_deg_s) if fresh else None)

    def _select_type(self, index: int) -> None:
        """The PLC's ``pallet_type``: this type only. A type the config lists (``[pallet] types``) restricts the
        pipeline's search to it, no rebuild (the models are built); another type gets a pipeline of its own, as
        every type did before several could be configured; ``PALLET_TYPE_ALL``: every configured type again."""
        configured = configured_type_names(self.settings.pallet)
        name = None if index == PALLET_TYPE_ALL else self.types[index]
        log.info("pallet type %s selected by the PLC", name or "(every configured type)")
        if name is None or name in configured:
            if list(self.pipeline.estimator.types.names) != configured:
                self._rebuild(self.settings)
            self.pipeline.restrict_type(name)
        else:
            self._rebuild(replace(self.settings, pallet=replace(self.settings.pallet, type=name, types=[])))

    def _rebuild(self, settings: Settings) -> None:
        """A new pipeline for ``settings``' pallet types, the PLC's sequence going on (it never goes back)."""
        sequence, keep_slices = self.pipeline.sequence, self.pipeline.keep_slices
        self.pipeline = Pipeline(settings, resolve_pallet_type(settings.pallet))
        self.pipeline.sequence = sequence
        self.pipeline.keep_slices = keep_slices

    def _apply_box(self, cmds: Commands) -> None:
        """The PLC's volume box (box_source plc) to put-away, or back to the drop point's default box."""
        from appliance.putaway.stage import PutawayStage, VehicleBox
        if self.pipeline.putaway is None:
            self.pipeline.putaway = PutawayStage(self.pipeline.settings, self.pipeline.pallet)
        self.pipeline.putaway.plc_box = None if cmds.box_source != "plc" else VehicleBox(
            cmds.box_x_mm, cmds.box_y_mm, cmds.box_z_mm, cmds.box_length_mm, cmds.box_width_mm, cmds.box_height_mm,
            cmds.box_yaw_deg)

    def _stalled(self, idle_s: float) -> None:
        reason = f"no frame for {idle_s * 1000:.0f} ms"
        self._publish(self.box.latest().invalidated(reason, camera_ok=False))
        self.notifier.status(format_status("camera lost", self.loop.stats.fps(), reason))
        self._fault("camera_lost", reason)

    def _fault(self, kind: str, message: str) -> None:
        """A fault (camera lost, source error, internal error): record the frames that led to it."""
        if self.incidents is not None:
            self.incidents.trigger(kind, message)

    def _disarm(self) -> None:
        if self.incidents is not None:
            self.incidents.disarm()

    def _tick(self) -> None:
        self.notifier.tick()

    def _status(self, line: str) -> None:
        print(line, flush=True)
        snap = self.box.latest()
        self.notifier.status(format_status("running" if snap.camera_ok else "camera lost",
                                           self.loop.stats.fps(), snap.reason))
