"""The one description of everything palletd exchanges with a PLC.

Every published value and every command is listed here exactly once, with
its unit, its scale, its Modbus register and its CAN signal. The encoders,
the Modbus server, the CAN publisher, the DBC file and the register table in
``docs/fieldbus.md`` are all computed from these tables, so a PLC engineer's
map cannot disagree with what goes on the wire. Changing a row here and
running ``palletd fieldbus-map`` is the only way to change the interface; a
test fails while the committed DBC or markdown still shows the old one.

Conventions (written out for PLC engineers in docs/fieldbus.md):

- physical value = raw integer × ``scale``; units as docs/frames.md (mm, °, ms);
- Modbus addresses are 0-based PDU addresses; 32-bit values occupy two
  registers, high word first; published values are input registers (FC4),
  commands holding registers (FC3/FC6/FC16);
- CAN signals are Intel (little-endian) byte order, start bit counted from
  bit 0 of byte 0, classic 8-byte frames with 11-bit identifiers
  ``can.base_id + offset``.
"""

from __future__ import annotations

from dataclasses import dataclass

from appliance.settings import MODES, TARGET_RULES

#: Bumped whenever a register, signal, scale or range changes meaning. 2: put-away (issue 20): the ``mode``
#: command, the put-away results in input registers 29..45 (``sequence`` a third time at 46, the end of the whole
#: block; its copy at 28 stays, so schema 1's block 0..28 reads as before) and CAN messages 0x06..0x08. 3: several
#: pallet types at once (issue 19): the tracked target's ``pallet_type`` and ``type_unclear`` in input registers
#: 47..48 (``sequence`` a fourth time at 49; its copies at 28 and 46 stay), CAN message 0x09, and the
#: ``pallet_type`` command's value ``PALLET_TYPE_ALL``.
SCHEMA_VERSION = 3

#: the last register of schema 1's input block, where ``sequence``'s second copy stays: a PLC programmed for it reads
#: registers 0..28 and checks both ends exactly as before
SCHEMA1_LAST_INPUT = 28
#: the last register of schema 2's input block, where ``sequence``'s third copy stays, for the same reason
SCHEMA2_LAST_INPUT = 46

#: the ``pallet_type`` command's value for "every type the config lists" (``[pallet] types``, issue 19): what it
#: reads at start where several are configured; any other value is one type's index, "this type only"
PALLET_TYPE_ALL = 255

#: which box ``volume`` mode checks (the ``box_source`` command): the drop point's default box, or the PLC's
BOX_SOURCES = ("drop", "plc")

#: Raw ranges of the Modbus register types.
TYPE_RANGES: dict[str, tuple[int, int]] = {
    "uint16": (0, 0xFFFF),
    "int16": (-0x8000, 0x7FFF),
    "uint32": (0, 0xFFFF_FFFF),
    "int32": (-0x8000_0000, 0x7FFF_FFFF),
}
#: 16-bit registers per type.
TYPE_WORDS: dict[str, int] = {"uint16": 1, "int16": 1, "uint32": 2, "int32": 2}

DEFAULT_CAN_BASE_ID = 0x300
DEFAULT_CAN_PERIOD_MS = 20
DEFAULT_STALE_MS = 100.0

#: Every CAN frame carries an AUTOSAR-E2E-style header in its first 12 bits:
#: the CRC-8 in byte 0 and a 4-bit rolling counter in the low nibble of
#: byte 1. Transmitted frames also carry the low 4 bits of ``sequence`` in the
#: high nibble of byte 1 (the "frame tag"), so a PLC can tell that a pose and
#: an angles frame describe the same camera frame.
CAN_CRC_START, CAN_CRC_LENGTH = 0, 8
CAN_COUNTER_START, CAN_COUNTER_LENGTH = 8, 4
CAN_TAG_START, CAN_TAG_LENGTH = 12, 4
CAN_DLC = 8


@dataclass(frozen=True)
class CanMessage:
    """One classic CAN frame: identifier ``base_id + offset``, always 8 bytes."""

    key: str
    name: str  # DBC message name
    offset: int
    direction: str  # "tx": palletd → PLC, cyclic; "rx": PLC → palletd
    data_id: int  # E2E data ID, hashed into the CRC so a frame on the wrong ID fails the check
    doc: str


@dataclass(frozen=True)
class CanSignal:
    """Placement of one value in a CAN frame (Intel byte order)."""

    message: str  # CanMessage.key
    name: str  # DBC signal name, unique in the whole DBC
    start: int
    length: int
    signed: bool
    scale: float  # physical per raw unit on CAN (may be coarser than on Modbus: 8 bytes are few)


@dataclass(frozen=True)
class Published:
    """A value palletd publishes, taken from :class:`appliance.snapshot.Snapshot`.

    ``registers`` lists the first input register of each copy; ``sequence``
    appears at both ends of the block (and at the end of schema 1's block), so
    a client can prove that one block read came from one frame. ``wrap`` values (counters, time stamps)
    wrap modulo the type's range; all others saturate at its limits.
    """

    name: str
    attr: str  # Snapshot attribute ("" = computed by the encoder: the status word)
    unit: str
    scale: float  # physical per raw unit on Modbus
    type: str
    registers: tuple[int, ...]
    can: CanSignal | None
    doc: str
    wrap: bool = False


@dataclass(frozen=True)
class StatusBit:
    """One bit of the status word (input register 1, CAN status byte 2)."""

    name: str
    bit: int
    doc: str


@dataclass(frozen=True)
class Command:
    """A value the PLC writes; ``lo``..``hi`` is the allowed physical range (inclusive).

    A write outside the range, or of a value that is not a whole number of
    ``scale`` steps, is refused whole (Modbus exception 3, CAN frame counted
    and dropped) and the previous value stays in force. ``choices`` names the
    raw values 0, 1, ... of an enumerated command.
    """

    name: str  # attribute of fieldbus.commands.Commands ("reset", "record" are special: rising edges, EDGE_COMMANDS)
    unit: str
    scale: float
    type: str
    register: int
    lo: float
    hi: float
    can: CanSignal
    doc: str
    choices: tuple[str, ...] | None = None


CAN_MESSAGES: tuple[CanMessage, ...] = (
    CanMessage("status", "PALLETD_Status", 0x00, "tx", 0x0A50,
               "Status bits, sequence, result age, pallets seen, frames per second."),
    CanMessage("pose", "PALLETD_Pose", 0x01, "tx", 0x0A51,
               "Reference point of the target pallet in the vehicle frame (x forward, y left, z up)."),
    CanMessage("angles", "PALLETD_Angles", 0x02, "tx", 0x0A52, "Yaw, α and β of the target pallet."),
    CanMessage("measure", "PALLETD_Measure", 0x03, "tx", 0x0A53, "Distance, quality Q, processing latency."),
    CanMessage("pocket_left", "PALLETD_PocketLeft", 0x04, "tx", 0x0A54,
               "Centre of the left fork pocket in the vehicle frame."),
    CanMessage("pocket_right", "PALLETD_PocketRight", 0x05, "tx", 0x0A55,
               "Centre of the right fork pocket in the vehicle frame."),
    CanMessage("putaway", "PALLETD_Putaway", 0x06, "tx", 0x0A56,
               "Put-away flags and age, the rack beam's distance and top-edge height (vehicle frame)."),
    CanMessage("putaway_bay", "PALLETD_PutawayBay", 0x07, "tx", 0x0A57,
               "The beam's yaw, the bay's clear width, the drop volume's seen fraction, the mode in force."),
    CanMessage("putaway_drop", "PALLETD_PutawayDrop", 0x08, "tx", 0x0A58,
               "The drop point (where the pallet's reference point goes) in the vehicle frame."),
    CanMessage("pallet_type", "PALLETD_PalletType", 0x09, "tx", 0x0A59,
               "The tracked target's pallet type and whether the two best types fit it alike."),
    CanMessage("command", "PLC_Command", 0x10, "rx", 0x0A60,
               "Enable, reset, record, pallet type, target selection rule and mode."),
    CanMessage("target", "PLC_TargetHints", 0x11, "rx", 0x0A61,
               "Hints for the 'expected' target rule: expected distance, lateral offset, tolerance."),
    CanMessage("odometry", "PLC_Odometry", 0x12, "rx", 0x0A62,
               "Vehicle speed and yaw rate, for the tracker's prediction."),
    CanMessage("box", "PLC_VolumeBox", 0x13, "rx", 0x0A63,
               "Volume mode, box_source plc: the box's centre x, y and bottom z in the vehicle frame."),
    CanMessage("box_size", "PLC_VolumeBoxSize", 0x14, "rx", 0x0A64,
               "Volume mode, box_source plc: the box's length (along its x), width, height and yaw."),
)
MESSAGES_BY_KEY: dict[str, CanMessage] = {m.key: m for m in CAN_MESSAGES}



STATUS_BITS: tuple[StatusBit, ...] = (
    StatusBit("pallet_found", 0, "fork pockets of a pallet found in this frame"),
    StatusBit("pose_valid", 1, "a measurement passed the quality gate in this frame"),
    StatusBit("tracked_valid", 2, "x, y, z, yaw, α, β, distance and the pockets come from a confirmed, fresh "
                                 "track of the target (possibly predicted, see result_age); all 0 otherwise"),
    StatusBit("alpha_valid", 3, "α passed the outlier check"),
    StatusBit("beta_valid", 4, "β passed the outlier check"),
    StatusBit("camera_ok", 5, "the camera delivers frames"),
    StatusBit("fault", 6, "the appliance has a fault (see the service log)"),
    StatusBit("stale", 7, "set by the fieldbus itself: no new frame for longer than stale_ms; "
                          "bits 0..5 are then cleared whatever the last frame said"),
)

#: The put-away flags word (input register 29, CAN PALLETD_Putaway byte 2). Cleared whole when stale, as the
#: status word's valid bits are.
PUTAWAY_BITS: tuple[StatusBit, ...] = (
    StatusBit("beam_valid", 0, "mode rack or volume: the drop level's front beam was found in this frame; "
                               "beam_x/z/yaw and the drop point are its, all 0 otherwise"),
    StatusBit("width_valid", 1, "both uprights beside the bay were found: clear_width is the bay's"),
    StatusBit("volume_valid", 2, "mode volume: the drop volume was checked in this frame (free/occupied/unknown "
                                 "below; no beam and no box: not checked)"),
    StatusBit("volume_free", 3, "the drop volume holds no measured points, at least [putaway] "
                                "min_seen_fraction of it was seen and no surface in front of it hides any of its "
                                "front layer; never set on a volume mostly unseen"),
    StatusBit("volume_occupied", 4, "the drop volume holds measured points (after outlier rejection)"),
    StatusBit("volume_unknown", 5, "checked, neither free nor occupied: too little of the volume seen, or its "
                                   "front hidden by something standing before it"),
)


def _sig(message: str, name: str, start: int, length: int, signed: bool, scale: float) -> CanSignal:
    return CanSignal(message, name, start, length, signed, scale)


# Input registers (FC4), 0-based. Register 28 repeats register 0.
PUBLISHED: tuple[Published, ...] = (
    Published("sequence", "sequence", "", 1, "uint16", (0, SCHEMA1_LAST_INPUT, SCHEMA2_LAST_INPUT, 49),
              _sig("status", "status_sequence", 32, 16, False, 1),
              "frame result counter, +1 per processed frame (mod 65536); on Modbus at both ends of the block",
              wrap=True),
    Published("status", "", "bits", 1, "uint16", (1,), _sig("status", "status_bits", 16, 8, False, 1),
              "status word, bits below"),
    Published("result_age", "result_age", "frames", 1, "uint16", (2,),
              _sig("status", "status_result_age", 24, 8, False, 1),
              "frames since the last accepted measurement; 0 = measured in this frame, saturates at 255"),
    Published("pallets_seen", "pallets_seen", "", 1, "uint16", (3,),
              _sig("status", "status_pallets_seen", 48, 8, False, 1), "pallets accepted in this frame"),
    Published("timestamp", "timestamp_ms", "ms", 1, "uint32", (4,), None,
              "capture time stamp of the frame (source clock, wraps mod 2³²); Modbus only", wrap=True),
    Published("x", "x_mm", "mm", 0.1, "int32", (6,), _sig("pose", "pose_x", 16, 16, True, 1),
              "reference point, forward of the fork centre"),
    Published("y", "y_mm", "mm", 0.1, "int32", (8,), _sig("pose", "pose_y", 32, 16, True, 1),
              "reference point, left of the fork centre"),
    Published("z", "z_mm", "mm", 0.1, "int32", (10,), _sig("pose", "pose_z", 48, 16, True, 1),
              "reference point, above the floor"),
    Published("yaw", "yaw_deg", "deg", 0.01, "int16", (12,), _sig("angles", "angles_yaw", 16, 16, True, 0.01),
              "heading of the pallet's depth axis in the vehicle frame, counter-clockwise seen from above; "
              "0 = face square to the vehicle"),
    Published("alpha", "alpha_deg", "deg", 0.01, "int16", (13,),
              _sig("angles", "angles_alpha", 32, 16, True, 0.01),
              "α: angle at the fork centre from the forward axis to the reference point; "
              "0 = centred, negative = pallet to the right"),
    Published("beta", "beta_deg", "deg", 0.01, "int16", (14,), _sig("angles", "angles_beta", 48, 16, True, 0.01),
              "β: angle at the reference point between the line back to the fork centre and the "
              "line to the pallet's right end; 90 = centred and square"),
    Published("quality", "quality", "", 0.01, "uint16", (15,),
              _sig("measure", "measure_quality", 32, 16, False, 0.01),
              "fit quality Q = 10 r / rmse of the accepted pallet"),
    Published("distance", "distance_mm", "mm", 0.1, "uint32", (16,),
              _sig("measure", "measure_distance", 16, 16, False, 1),
              "fork centre to reference point, in the floor plane"),
    Published("left_pocket_x", "left_pocket_x_mm", "mm", 0.1, "int32", (18,),
              _sig("pocket_left", "pocket_left_x", 16, 16, True, 1), "left fork pocket centre, forward"),
    Published("left_pocket_y", "left_pocket_y_mm", "mm", 0.1, "int32", (20,),
              _sig("pocket_left", "pocket_left_y", 32, 16, True, 1), "left fork pocket centre, left"),
    Published("right_pocket_x", "right_pocket_x_mm", "mm", 0.1, "int32", (22,),
              _sig("pocket_right", "pocket_right_x", 16, 16, True, 1), "right fork pocket centre, forward"),
    Published("right_pocket_y", "right_pocket_y_mm", "mm", 0.1, "int32", (24,),
              _sig("pocket_right", "pocket_right_y", 32, 16, True, 1), "right fork pocket centre, left"),
    Published("latency", "latency_ms", "ms", 0.1, "uint16", (26,),
              _sig("measure", "measure_latency", 48, 16, False, 0.1),
              "capture to result, this frame"),
    Published("fps", "fps", "1/s", 0.01, "uint16", (27,), _sig("status", "status_fps", 56, 8, False, 0.5),
              "processed frames per second (recent average)"),
    # put-away (issue 20): valid only with the putaway flags below
    Published("putaway_mode", "mode", "", 1, "uint16", (29,),
              _sig("putaway_bay", "putaway_bay_mode", 56, 8, False, 1),
              "the mode this result was computed in: " + ", ".join(f"{i} = {m}" for i, m in enumerate(MODES))),
    Published("putaway_flags", "", "bits", 1, "uint16", (30,),
              _sig("putaway", "putaway_flags", 16, 8, False, 1), "put-away flags word, bits below"),
    Published("putaway_age", "putaway_age", "frames", 1, "uint16", (31,),
              _sig("putaway", "putaway_age", 24, 8, False, 1),
              "frames since the beam was last found; 0 = in this frame, saturates at 255"),
    Published("beam_x", "beam_x_mm", "mm", 0.1, "int32", (32,), _sig("putaway", "putaway_beam_x", 32, 16, True, 1),
              "where the vehicle's forward axis meets the front beam's front face, forward of the fork centre"),
    Published("beam_z", "beam_z_mm", "mm", 0.1, "int32", (34,), _sig("putaway", "putaway_beam_z", 48, 16, True, 1),
              "the front beam's top edge above the floor"),
    Published("beam_yaw", "beam_yaw_deg", "deg", 0.01, "int16", (36,),
              _sig("putaway_bay", "putaway_bay_beam_yaw", 16, 16, True, 0.01),
              "heading of the beam's normal into the rack, as a pallet's yaw (0 = beam square to the vehicle)"),
    Published("clear_width", "clear_width_mm", "mm", 1, "uint16", (37,),
              _sig("putaway_bay", "putaway_bay_clear_width", 32, 16, False, 1),
              "between the inner faces of the uprights beside the bay (valid with width_valid)"),
    Published("drop_x", "drop_x_mm", "mm", 0.1, "int32", (38,),
              _sig("putaway_drop", "putaway_drop_x", 16, 16, True, 1),
              "drop point: the placed pallet's reference point ([putaway] overhang_mm ahead of the beam), forward"),
    Published("drop_y", "drop_y_mm", "mm", 0.1, "int32", (40,),
              _sig("putaway_drop", "putaway_drop_y", 32, 16, True, 1), "drop point, left"),
    Published("drop_z", "drop_z_mm", "mm", 0.1, "int32", (42,),
              _sig("putaway_drop", "putaway_drop_z", 48, 16, True, 1), "drop point, above the floor"),
    Published("volume_points", "volume_points", "", 1, "uint16", (44,), None,
              "measured points inside the drop volume (after outlier rejection); Modbus only"),
    Published("seen_fraction", "seen_fraction", "", 0.001, "uint16", (45,),
              _sig("putaway_bay", "putaway_bay_seen", 48, 8, False, 0.005),
              "fraction of the drop volume the camera saw (ray cast: not hidden, not without depth)"),
    # several pallet types (issue 19): valid with tracked_valid, as the pose is
    Published("pallet_type", "pallet_type", "", 1, "uint16", (47,),
              _sig("pallet_type", "pallet_type_index", 16, 8, False, 1),
              "the tracked target's pallet type, as the pallet_type command indexes them; it changes only after "
              "another type fitted best in [tracking] type_switch_frames consecutive frames"),
    Published("type_unclear", "type_unclear", "", 1, "uint16", (48,),
              _sig("pallet_type", "pallet_type_unclear", 24, 1, False, 1),
              "1 = the two best types fit the target alike (within 5 % of Q, 10 % where half its template is "
              "matched: an EPAL's and an EUR 6's 800 mm sides) and its length did not tell them apart, or its "
              "last frame fitted another type best; the type is then the one kept"),
)
PUBLISHED_BY_NAME: dict[str, Published] = {p.name: p for p in PUBLISHED}

# Holding registers (FC3 read, FC6/FC16 write), 0-based.
COMMANDS: tuple[Command, ...] = (
    Command("enabled", "", 1, "uint16", 0, 0, 1, _sig("command", "command_enable", 16, 1, False, 1),
            "1 = estimate, 0 = idle (published valid flags stay cleared)"),
    Command("reset", "", 1, "uint16", 1, 0, 1, _sig("command", "command_reset", 17, 1, False, 1),
            "a 0 → 1 change drops the track and the α/β history; write 0 again before the next reset"),
    Command("pallet_type", "", 1, "uint16", 2, 0, 255, _sig("command", "command_pallet_type", 24, 8, False, 1),
            "this type only: index into the pallet types, the built-in catalogue in its order (0-15), then the "
            "config's [pallet.custom] types by name (from 16); indices beyond them are refused; "
            f"{PALLET_TYPE_ALL} = every type of [pallet] types (the start value where it lists several)"),
    Command("target_rule", "", 1, "uint16", 3, 0, len(TARGET_RULES) - 1,
            _sig("command", "command_target_rule", 32, 8, False, 1),
            "which pallet is the target when several are seen", choices=TARGET_RULES),
    Command("target_index", "", 1, "uint16", 4, 0, 9, _sig("command", "command_target_index", 40, 8, False, 1),
            "for rule 'index': the n-th pallet from the left"),
    Command("expected_distance_mm", "mm", 1, "uint16", 5, 0, 10000,
            _sig("target", "target_expected_distance", 16, 16, False, 1),
            "for rule 'expected': expected distance to the pallet"),
    Command("expected_lateral_mm", "mm", 1, "int16", 6, -5000, 5000,
            _sig("target", "target_expected_lateral", 32, 16, True, 1),
            "for rule 'expected': expected lateral offset, positive = left"),
    Command("tolerance_mm", "mm", 1, "uint16", 7, 1, 5000,
            _sig("target", "target_tolerance", 48, 16, False, 1),
            "for rule 'expected': accepted deviation from the expected position"),
    Command("speed_mm_s", "mm/s", 1, "int16", 8, -5000, 5000,
            _sig("odometry", "odometry_speed", 16, 16, True, 1),
            "vehicle speed along x, positive = forward"),
    Command("yaw_rate_deg_s", "deg/s", 0.01, "int16", 9, -180, 180,
            _sig("odometry", "odometry_yaw_rate", 32, 16, True, 0.01),
            "vehicle yaw rate, positive = turning left"),
    Command("record", "", 1, "uint16", 10, 0, 1, _sig("command", "command_record", 18, 1, False, 1),
            "a 0 → 1 change writes an incident recording of the last [diagnostics] incident_seconds of frames "
            "(/var/lib/palletd/incidents); write 0 again before the next one"),
    Command("mode", "", 1, "uint16", 11, 0, len(MODES) - 1, _sig("command", "command_mode", 48, 8, False, 1),
            "what the loop computes: pick (find the pallet), rack (the rack beam and the drop point), volume "
            "(the beam and whether its drop volume is free); the pick flags stay cleared outside pick, the "
            "put-away flags outside rack/volume", choices=MODES),
    Command("box_source", "", 1, "uint16", 12, 0, len(BOX_SOURCES) - 1,
            _sig("command", "command_box_source", 56, 8, False, 1),
            "volume mode: check the drop point's default box ([putaway] section) or the box below",
            choices=BOX_SOURCES),
    Command("box_x_mm", "mm", 1, "int16", 13, -5000, 10000, _sig("box", "box_x", 16, 16, True, 1),
            "PLC box: centre, forward of the fork centre"),
    Command("box_y_mm", "mm", 1, "int16", 14, -5000, 5000, _sig("box", "box_y", 32, 16, True, 1),
            "PLC box: centre, left of the fork centre"),
    Command("box_z_mm", "mm", 1, "int16", 15, -1000, 10000, _sig("box", "box_z", 48, 16, True, 1),
            "PLC box: its bottom, above the floor"),
    Command("box_length_mm", "mm", 1, "uint16", 16, 1, 4095, _sig("box_size", "box_length", 16, 12, False, 1),
            "PLC box: length along its own x (forward at yaw 0)"),
    Command("box_width_mm", "mm", 1, "uint16", 17, 1, 4095, _sig("box_size", "box_width", 28, 12, False, 1),
            "PLC box: width"),
    Command("box_height_mm", "mm", 1, "uint16", 18, 1, 4095, _sig("box_size", "box_height", 40, 12, False, 1),
            "PLC box: height above its bottom"),
    Command("box_yaw_deg", "deg", 0.01, "int16", 19, -20, 20, _sig("box_size", "box_yaw", 52, 12, True, 0.01),
            "PLC box: turned counter-clockwise seen from above"),
)
COMMANDS_BY_NAME: dict[str, Command] = {c.name: c for c in COMMANDS}
#: Commands that make up the odometry input; a write of any of them stamps Commands.odometry_s.
ODOMETRY_COMMANDS = ("speed_mm_s", "yaw_rate_deg_s")
#: Commands that act on a 0 → 1 change (per bus), not on their level: name -> the counter in Commands it bumps.
EDGE_COMMANDS: dict[str, str] = {"reset": "reset_count", "record": "record_count"}


def check_base_id(base_id: int) -> None:
    """Raise ValueError when ``base_id + offset`` of some message does not fit an 11-bit identifier."""
    top = base_id + max(m.offset for m in CAN_MESSAGES)
    if base_id < 0 or top > 0x7FF:
        raise ValueError(f"can.base_id 0x{base_id:X}: identifiers up to 0x{top:X} exceed 11 bits "
                         f"(at most 0x{0x7FF - max(m.offset for m in CAN_MESSAGES):X})")


def input_register_count() -> int:
    """Registers in the published block (addresses 0 .. count-1)."""
    return max(r + TYPE_WORDS[p.type] for p in PUBLISHED for r in p.registers)


def holding_register_count() -> int:
    """Registers in the command block (addresses 0 .. count-1)."""
    return max(c.register + TYPE_WORDS[c.type] for c in COMMANDS)


def signals_of(message: str) -> list[tuple[str, CanSignal]]:
    """(schema name, signal) of every value in one CAN message, by start bit."""
    rows = [(p.name, p.can) for p in PUBLISHED if p.can and p.can.message == message]
    rows += [(c.name, c.can) for c in COMMANDS if c.can.message == message]
    return sorted(rows, key=lambda row: row[1].start)


def check_schema() -> None:
    """Raise ValueError if two values share a register or a CAN bit, or a value does not fit.

    Run by the tests and at import of the encoders, because an overlap would
    silently corrupt a neighbouring value on the wire.
    """
    used: dict[int, str] = {}
    for p in PUBLISHED:
        if p.type not in TYPE_RANGES:
            raise ValueError(f"{p.name}: unknown type {p.type}")
        for reg in p.registers:
            for r in range(reg, reg + TYPE_WORDS[p.type]):
                if r in used:
                    raise ValueError(f"input register {r}: {p.name} overlaps {used[r]}")
                used[r] = p.name
    if sorted(used) != list(range(input_register_count())):
        raise ValueError("input registers must be contiguous from 0")
    ends = (0, SCHEMA1_LAST_INPUT, SCHEMA2_LAST_INPUT, input_register_count() - 1)
    if PUBLISHED_BY_NAME["sequence"].registers != ends:
        raise ValueError("sequence must be the first and the last input register, and stay at the ends of schema 1's "
                         f"and schema 2's blocks ({SCHEMA1_LAST_INPUT}, {SCHEMA2_LAST_INPUT})")
    held: dict[int, str] = {}
    for c in COMMANDS:
        if TYPE_WORDS[c.type] != 1:
            raise ValueError(f"{c.name}: commands are single registers, so FC6 can write each one whole")
        if c.register in held:
            raise ValueError(f"holding register {c.register}: {c.name} overlaps {held[c.register]}")
        held[c.register] = c.name
        lo, hi = TYPE_RANGES[c.type]
        if not (lo <= round(c.lo / c.scale) <= round(c.hi / c.scale) <= hi):
            raise ValueError(f"{c.name}: range {c.lo}..{c.hi} does not fit {c.type} at scale {c.scale}")
        s = c.can
        slo, shi = (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.signed else (0, (1 << s.length) - 1)
        if not (slo <= round(c.lo / s.scale) <= round(c.hi / s.scale) <= shi):
            raise ValueError(f"{c.name}: range {c.lo}..{c.hi} does not fit CAN signal {s.name}")
    for m in CAN_MESSAGES:
        bits: dict[int, str] = {}
        header = [("crc", CAN_CRC_START, CAN_CRC_LENGTH), ("counter", CAN_COUNTER_START, CAN_COUNTER_LENGTH)]
        if m.direction == "tx":
            header.append(("frame_tag", CAN_TAG_START, CAN_TAG_LENGTH))
        rows = [(n, st, ln) for n, st, ln in header] + [(n, s.start, s.length) for n, s in signals_of(m.key)]
        for name, start, length in rows:
            if start + length > CAN_DLC * 8:
                raise ValueError(f"{m.name}.{name} runs past the frame")
            for b in range(start, start + length):
                if b in bits:
                    raise ValueError(f"{m.name} bit {b}: {name} overlaps {bits[b]}")
                bits[b] = name
    if len({m.offset for m in CAN_MESSAGES}) != len(CAN_MESSAGES):
        raise ValueError("two CAN messages share an identifier offset")
    if len({m.data_id for m in CAN_MESSAGES}) != len(CAN_MESSAGES):
        raise ValueError("two CAN messages share an E2E data ID")
    names = [s.name for m in CAN_MESSAGES for _, s in signals_of(m.key)]
    if len(set(names)) != len(names):
        raise ValueError("CAN signal names must be unique in the DBC")


check_schema()
