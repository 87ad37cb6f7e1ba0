"""Typed settings of every part of the appliance, with defaults and limits.

These dataclasses are the single description of what can be configured.
:mod:`appliance.config` reads TOML into them, checking each key against the
field's type and ``limits`` metadata, so an unknown key or an out-of-range
value names itself. Parts of the program take the section they need
(the estimator takes :class:`EstimatorSettings`), never the raw TOML.
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass, field
from typing import Any

from appliance.pallet_types import BUILTIN


def setting(default: Any = MISSING, lo: float | None = None, hi: float | None = None,
            choices: tuple[str, ...] | None = None, doc: str = "", gt: float | None = None) -> Any:
    """A dataclass field with its allowed range (``lo`` <= value <= ``hi``, value > ``gt``) or choices as
    metadata. Without a default the key is required (only in tables of tables, like ``[pallet.custom.NAME]``:
    a section's keys all have defaults)."""
    meta = {"lo": lo, "hi": hi, "gt": gt, "choices": choices, "doc": doc}
    if default is MISSING:
        return field(metadata=meta)
    if isinstance(default, list | dict):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


SOURCE_KINDS = ("simulator", "folder", "realsense-file", "d415")
#: pallets as they are in a warehouse (issue 16): damage, dark and plastic pallets, film, beams, tilt, stacks,
#: close neighbours, partial views, and a mix of them (drivers/simulator/scenarios.py says what each draws)
WAREHOUSE_SCENARIOS = ("damaged", "dark", "wrapped", "beam", "tilted", "stacked", "close", "partial", "warehouse")
#: commissioning scenes (``palletd calibrate mount``): a clear floor, and a pallet at a known place on it
CALIBRATION_SCENARIOS = ("calibration", "calibration-pallet")
#: one scenario per built-in pallet type (issue 19): ``type-NAME`` shows that type alone on the floor
TYPE_SCENARIOS = tuple(f"type-{name}" for name in BUILTIN)
#: the types the ``mixed`` scenario shows (several at once, issue 19; the accuracy harness configures them all for
#: it): an EPAL from both sides, the EUR 6's 800 mm side (the EPAL short side's near twin: both 800 mm, pockets
#: 45 mm apart in width), CP1 and CP3
MIXED_TYPES = ("epal", "epal-long", "eur6-long", "cp1", "cp3")
#: put-away scenes (issue 20): a rack bay in front of a vehicle carrying a pallet, its drop slot empty, holding a
#: pallet, or debris (drivers/simulator/scenarios.py)
PUTAWAY_SCENARIOS = ("bay-empty", "bay-occupied", "bay-debris")
SCENARIOS = ("floor", "loaded", "rack", "pair", "long", "turned", "empty", "approach", "rack-approach", "still",
             *WAREHOUSE_SCENARIOS, *CALIBRATION_SCENARIOS, "teach", "teach-long", *TYPE_SCENARIOS, "mixed",
             *PUTAWAY_SCENARIOS)
RS_FILTERS = ("decimation", "spatial", "temporal", "hole_filling", "threshold")
#: simulator depth models: exact render, the RMS-formula D415 (drivers/simulator/noise.py), the D4xx model
#: calibrated on real frames (drivers/simulator/d4xx.py)
NOISE_MODELS = ("ideal", "d415", "d415-real")
TARGET_RULES = ("forward", "nearest", "leftmost", "rightmost", "expected", "index")
#: what the loop computes (the PLC's ``mode`` command, ``palletd replay/evaluate --mode``): pick a pallet (the
#: estimator), find the rack beam, check the drop volume (appliance/putaway, issue 20)
MODES = ("pick", "rack", "volume")


@dataclass
class SourceSettings:
    kind: str = setting("simulator", choices=SOURCE_KINDS, doc="where frames come from")
    path: str = setting("", doc="recording folder, .bag or .db3 (folder / realsense-file)")
    scenario: str = setting("floor", choices=SCENARIOS, doc="simulator scenario")
    seed: int = setting(0, 0, 2**31 - 1, doc="simulator seed")
    width: int = setting(848, 64, 1920, doc="depth stream width (px)")
    height: int = setting(480, 48, 1080, doc="depth stream height (px)")
    fps: float = setting(30.0, 1.0, 90.0, doc="frames per second")
    loop: bool = setting(False, doc="restart recordings at their end")
    realtime: bool = setting(True, doc="pace simulator/recordings at fps")
    serial: str = setting("", doc="D415 serial number; empty = the first found")
    filters: list = setting([], doc=f"RealSense post-filters, of {RS_FILTERS} (live camera and simulator)")
    noise: str = setting("d415", choices=NOISE_MODELS, doc="simulator depth model (d415-real: calibrated on "
                                                            "real D4xx frames)")
    frame_timeout_ms: float = setting(1000.0, 50.0, 60000.0, doc="no frame this long = camera fault")


@dataclass
class MountSettings:
    """Camera mount. height/pitch/roll level the image; x/y/z/yaw place the
    camera in the vehicle frame (x forward, y left, z up, origin at the fork
    centre on the floor)."""

    height_mm: float = setting(600.0, 0.0, 5000.0)
    pitch_deg: float = setting(0.0, -45.0, 45.0, doc="negative = looking down")
    roll_deg: float = setting(0.0, -20.0, 20.0)
    x_mm: float = setting(0.0, -5000.0, 5000.0, doc="camera ahead of the fork centre")
    y_mm: float = setting(0.0, -2000.0, 2000.0, doc="camera left of the fork centre")
    yaw_deg: float = setting(0.0, -45.0, 45.0, doc="camera yaw in the vehicle frame, positive = left")
    from_recording: bool = setting(True, doc="use a recording's own mount when it has one")
    estimate_floor: bool = setting(False, doc="frames without a mount: estimate height, pitch and roll from the "
                                              "floor in view (RANSAC) instead of using the values above")
    floor_frames: int = setting(15, 1, 300, doc="with estimate_floor: the mount is the median of this many last "
                                                "floor fits (a rigid mount; one fit scatters by ~±15 mm, ±0.3°)")


@dataclass
class CustomPalletSettings:
    """One ``[pallet.custom.NAME]`` table: a pallet described by its face, the arguments of
    :func:`appliance.pallet_types.custom` (mm). Its geometry checks (:func:`appliance.pallet_types.face_problems`)
    are reported against the key they are about."""

    face_width_mm: float = setting(gt=0.0, doc="width of the face the camera sees")
    height_mm: float = setting(gt=0.0, doc="underside to deck top")
    length_mm: float = setting(gt=0.0, doc="depth, away from the face")
    block_x_mm: list[list[float]] = setting(doc="blocks (at least 3) as [left, right] edges from the face's left "
                                                "end; the pockets are either side of the middle one")
    pocket_height_mm: float = setting(gt=0.0, doc="height of the pocket opening")
    pocket_bottom_mm: float = setting(0.0, 0.0, doc="pocket opening's bottom above the underside: 0 = open to the "
                                                    "floor, more = on a bottom board")


@dataclass
class PalletSettings:
    type: str = setting("epal", doc="built-in type (epal, epal-long, eur6, cp1, gma, ...: "
                                         "appliance.pallet_types.BUILTIN) or the name of a [pallet.custom] entry")
    types: list[str] = setting([], doc="several types at once, each a built-in or [pallet.custom] name; the first "
                                       "is the default target type (and type's value); [] = type alone")
    custom: dict[str, CustomPalletSettings] = setting({}, doc="custom types by name: face geometry tables")


@dataclass
class EstimatorSettings:
    """Thesis Table A.1 and the gates of the quality check."""

    min_range_mm: float = setting(500.0, 100.0, 10000.0)
    max_range_mm: float = setting(4000.0, 200.0, 10000.0)
    slice_depth_mm: float = setting(400.0, 50.0, 2000.0)
    slice_step_mm: float = setting(100.0, 10.0, 1000.0)
    crop_margin_side_px: int = setting(80, 0, 400, doc="at 848 px width; scaled with resolution")
    crop_margin_vertical_px: int = setting(50, 0, 400, doc="at 848 px width; scaled with resolution")
    pocket_tolerance_mm: float = setting(50.0, 1.0, 200.0, doc="pocket width/height acceptance")
    pocket_y_diff_max_mm: float = setting(10.0, 1.0, 100.0)
    floor_closing_px: int = setting(5, 1, 50)
    max_yaw_deg: float = setting(45.0, 1.0, 45.0,
                                 doc="a face turned further is not searched for, and rejected (yaw_limit); the PLC "
                                     "reads alpha and decides what it picks (Table A.1's 15 deg was the thesis' case "
                                     "company's pick limit; pallets a person put down stand at up to ~38 deg in the "
                                     "real ToF recording)")
    search_yaw_deg: float = setting(25.0, 1.0, 45.0,
                                    doc="the yaw the slices, the pocket gates and the front view are sized for; a "
                                        "face turned beyond it, up to max_yaw_deg, is searched for only in a frame "
                                        "where nothing within it was found (the front view's turned planes)")
    quality_threshold: float = setting(0.5, 0.0, 100.0, doc="accept when Q = 10 r / rmse > this")
    icp_voxel_mm: float = setting(40.0, 1.0, 500.0, doc="kiss-icp voxel size = its capture range: a rough pose "
                                  "about this far off is pulled in (one size, no coarse-to-fine schedule)")
    icp_max_iterations: int = setting(30, 1, 500)
    inlier_distance_mm: float = setting(15.0, 1.0, 200.0, doc="correspondence distance for r and rmse")
    max_candidates: int = setting(10, 1, 10)
    face_alignment: bool = setting(True, doc="height and lateral position from the face's edges after ICP")
    side_face_yaw: bool = setting(True, doc="combine the face's yaw with the visible side face's direction")
    floor_snap_mm: float = setting(30.0, 0.0, 200.0,
                                   doc="a pallet underside this close to the floor stands on it (height from the "
                                       "mount); 0 = off, e.g. for an uncalibrated mount height")
    fill_holes: bool = setting(True, doc="the pallet search sees the depth with its small holes (no 15 px square "
                                         "at 848 px) filled by the farthest depth around them (dark faces); "
                                         "poses, the quality gate and the put-away volume check see the camera's")
    tie_mm: float = setting(25.0, 0.0, 1000.0,
                            doc="two pallets the target rule prefers within this of each other (forward: their "
                                "distances from the axis) are a tie: neither is the target, the frame says "
                                "target_unclear, until one is tracked; 0 = the rule picks one (a site setting, "
                                "not a PLC command: [target] is what the PLC may set)")
    frame_budget_ms: float = setting(33.0, 0.0, 1000.0,
                                     doc="CPU ms a frame may cost (one period at 30 fps): the front-view "
                                         "fallback stops when it is spent and the frame says budget_exhausted; "
                                         "the target's registration and gate always run; 0 = no budget")

    @property
    def searched_yaw_deg(self) -> float:
        """The yaw the search is sized for (slices, pocket gates, the front view's first passes): ``search_yaw_deg``,
        or ``max_yaw_deg`` where that is less (a site that picks only squarer pallets searches only for them)."""
        return min(self.search_yaw_deg, self.max_yaw_deg)


@dataclass
class TargetSettings:
    rule: str = setting("forward", choices=TARGET_RULES)
    expected_lateral_mm: float = setting(0.0, -5000.0, 5000.0, doc="rule 'expected': offset, positive = left")
    expected_distance_mm: float = setting(2000.0, 0.0, 10000.0, doc="rule 'expected': distance ahead")
    tolerance_mm: float = setting(300.0, 1.0, 5000.0)
    index: int = setting(0, 0, 9)


@dataclass
class TrackingSettings:
    confirm_after: int = setting(3, 1, 100, doc="consistent accepted measurements to confirm a track")
    drop_after_ms: float = setting(500.0, 10.0, 60000.0)
    gate_sigma: float = setting(4.0, 1.0, 20.0, doc="Mahalanobis gate")
    valid_position_sigma_mm: float = setting(5.0, 0.1, 100.0, doc="tracked_valid needs the filter's 1σ "
                                             "position within this (2σ = seed 001's 1 cm at 2 m)")
    valid_yaw_sigma_deg: float = setting(0.3, 0.01, 10.0, doc="tracked_valid needs the filter's 1σ yaw within "
                                         "this (0.3: tracked yaw p95 ≤ 0.3° on the approach; valid from ~2.4 m)")
    valid_max_age_ms: float = setting(100.0, 0.0, 10000.0, doc="tracked_valid needs a measurement of the target "
                                      "this recent (a track coasting on its prediction longer is not steered by)")
    alpha_outlier_deg: float = setting(2.0, 0.1, 45.0, doc="alpha_valid: within this of the recent median")
    beta_outlier_deg: float = setting(3.0, 0.1, 45.0, doc="beta_valid: within this of the recent median")
    switch_margin_mm: float = setting(200.0, 0.0, 5000.0, doc="the target moves to another confirmed track only "
                                      "when the target rule prefers it by this much (forward: 200 mm nearer the "
                                      "axis) ...")
    switch_after_frames: int = setting(5, 1, 1000, doc="... in this many consecutive frames")
    type_switch_frames: int = setting(5, 1, 1000, doc="several pallet types: a confirmed track changes its type only "
                                                      "after another type fitted it clearly best this many "
                                                      "consecutive frames")
    full_search_every: int = setting(10, 0, 1000, doc="while tracking, register the tracked pallets from their "
                                     "predicted poses without a pocket search, and every n-th frame search all "
                                     "depth slices (new pallets); 0 = always search")


@dataclass
class ModbusSettings:
    enabled: bool = setting(False)
    host: str = setting("127.0.0.1")
    port: int = setting(5020, 1, 65535)
    unit_id: int = setting(1, 0, 247)
    stale_ms: float = setting(100.0, 10.0, 10000.0, doc="no new result this long: valid flags clear, stale bit set")


@dataclass
class CanSettings:
    enabled: bool = setting(False)
    interface: str = setting("virtual", doc="python-can interface: socketcan, virtual, ...")
    channel: str = setting("palletd")
    bitrate: int = setting(500000, 10000, 1000000)
    period_ms: float = setting(20.0, 1.0, 1000.0)
    base_id: int = setting(0x300, 0, 0x7FF)
    stale_ms: float = setting(100.0, 10.0, 10000.0, doc="no new result this long: valid flags clear, stale bit set")


@dataclass
class ServiceSettings:
    status_interval_s: float = setting(1.0, 0.0, 3600.0, doc="status line period; 0 = none")
    log_level: str = setting("info", choices=("debug", "info", "warning", "error"))


@dataclass
class DiagnosticsSettings:
    """Diagnostics: the read-only page (:mod:`appliance.diagnostics`: off unless ``listen`` names an address) and
    the incident recordings (:mod:`appliance.incidents`: the last seconds of frames, written as a recording folder
    when the target is lost during an approach, on a fault, or when the PLC sets ``record``)."""

    listen: str = setting("", doc="HOST:PORT (or PORT: 127.0.0.1) of the read-only diagnostics page, /status and "
                                  "/metrics; \"\" = off. Reach it from a laptop through an SSH tunnel")
    incidents: bool = setting(True, doc="record incidents (needs a directory: incident_dir or the service's "
                                        "StateDirectory)")
    incident_dir: str = setting("", doc="where incidents are written; empty = $STATE_DIRECTORY/incidents (the "
                                        "service: /var/lib/palletd/incidents), none outside systemd")
    incident_seconds: float = setting(5.0, 0.5, 30.0, doc="frames kept before a trigger (at 848x480, 30 fps: "
                                                          "~25 MB of RAM a second)")
    incident_max_mb: float = setting(500.0, 1.0, 1_000_000.0, doc="all incidents together at most this; the "
                                                                  "oldest are removed first")
    incident_cooldown_s: float = setting(10.0, 0.0, 3600.0, doc="a trigger of the same kind within this of the "
                                                                "last one records nothing (a flapping trigger)")
    lost_frames: int = setting(5, 1, 300, doc="target lost: this many frames in a row without an accepted "
                                              "measurement ...")
    lost_window_s: float = setting(1.0, 0.1, 60.0, doc="... of a target that was tracked_valid within this")


@dataclass
class PutawaySettings:
    """Put-away (issue 20, :mod:`appliance.putaway`): the rack beam's search and the drop volume it defines. The
    drop point is where the pallet's reference point goes: on the vehicle's forward axis, its face ``overhang_mm``
    ahead of the front beam's front face, its underside on the beam; the default volume is the pallet's footprint
    (``[pallet] type``) grown by ``margin_mm`` on every side, from ``bottom_gap_mm`` above the beam's top edge (the
    beams and whatever lies flat on them stay below it) up to ``clearance_mm`` above it."""

    overhang_mm: float = setting(50.0, -500.0, 500.0, doc="placed pallet's face ahead of the beam's front face")
    margin_mm: float = setting(50.0, 0.0, 500.0, doc="drop volume: footprint grown by this on every side")
    bottom_gap_mm: float = setting(40.0, 0.0, 500.0, doc="drop volume's bottom above the beam's top edge")
    clearance_mm: float = setting(1000.0, 100.0, 5000.0, doc="drop volume's top above the beam's top edge")
    min_seen_fraction: float = setting(0.8, 0.05, 1.0, doc="a volume without points is free only when at least "
                                                           "this fraction of it was seen (ray cast), else unknown")
    beam_max_yaw_deg: float = setting(20.0, 1.0, 45.0, doc="beams turned further than this are not searched")
    beam_max_distance_mm: float = setting(3300.0, 500.0, 10000.0, doc="beams farther than this from the camera "
                                          "are not searched (a pallet is put away from 1-3 m)")
    edge_growth_px: float = setting(2.0, 0.0, 10.0,
                                    doc="a stereo camera's foreground fattening at the beam's top edge (px at "
                                        "the stream's resolution): a D4xx ~2 (drivers/simulator/d4xx.py), 0 for a "
                                        "sensor without")


@dataclass
class Settings:
    source: SourceSettings = field(default_factory=SourceSettings)
    mount: MountSettings = field(default_factory=MountSettings)
    pallet: PalletSettings = field(default_factory=PalletSettings)
    estimator: EstimatorSettings = field(default_factory=EstimatorSettings)
    target: TargetSettings = field(default_factory=TargetSettings)
    tracking: TrackingSettings = field(default_factory=TrackingSettings)
    modbus: ModbusSettings = field(default_factory=ModbusSettings)
    can: CanSettings = field(default_factory=CanSettings)
    service: ServiceSettings = field(default_factory=ServiceSettings)
    diagnostics: DiagnosticsSettings = field(default_factory=DiagnosticsSettings)
    putaway: PutawaySettings = field(default_factory=PutawaySettings)
