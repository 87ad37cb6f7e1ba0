"""The DBC file and the markdown register map, both computed from :mod:`fieldbus.schema`.

``palletd fieldbus-map --dbc FILE`` and ``--markdown FILE`` write them; the
committed ``fieldbus/palletd.dbc`` and ``docs/fieldbus.md`` are their output
for the default settings, and a test regenerates both and fails when the
committed copies differ, so the documents cannot lag behind the code.
"""

from __future__ import annotations

from cantools.database.can import Database, Message, Node, Signal
from cantools.database.conversion import BaseConversion

from fieldbus.schema import (
    CAN_COUNTER_LENGTH,
    CAN_COUNTER_START,
    CAN_CRC_LENGTH,
    CAN_CRC_START,
    CAN_DLC,
    CAN_MESSAGES,
    CAN_TAG_LENGTH,
    CAN_TAG_START,
    COMMANDS,
    COMMANDS_BY_NAME,
    DEFAULT_CAN_BASE_ID,
    DEFAULT_CAN_PERIOD_MS,
    DEFAULT_STALE_MS,
    PUBLISHED,
    PUBLISHED_BY_NAME,
    PUTAWAY_BITS,
    SCHEMA1_LAST_INPUT,
    SCHEMA2_LAST_INPUT,
    SCHEMA_VERSION,
    STATUS_BITS,
    TYPE_WORDS,
    CanMessage,
    CanSignal,
    check_base_id,
    holding_register_count,
    input_register_count,
    signals_of,
)

NODE_APPLIANCE = "palletd"
NODE_PLC = "PLC"


def _num(x: float) -> float | int:
    """Integers print without '.0' in the DBC and the tables."""
    return int(x) if float(x).is_integer() else x


_ASCII = {"α": "alpha", "β": "beta", "→": "->", "–": "-", "²": "^2", "³": "^3", "±": "+/-", "°": " deg"}


def _ascii(text: str) -> str:
    """DBC files are read as cp1252 or ASCII by most CAN tools; keep comments plain ASCII."""
    for uni, plain in _ASCII.items():
        text = text.replace(uni, plain)
    if not text.isascii():
        raise ValueError(f"non-ASCII text for the DBC: {text!r}")
    return text


def _signal_limits(sig: CanSignal) -> tuple[float, float]:
    lo, hi = (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.signed else (0, (1 << sig.length) - 1)
    return _num(round(lo * sig.scale, 6)), _num(round(hi * sig.scale, 6))


def _dbc_signal(name: str, start: int, length: int, *, signed: bool = False, scale: float = 1,
                unit: str = "", minimum: float | None = None, maximum: float | None = None,
                comment: str = "", receiver: str = NODE_PLC, choices: dict[int, str] | None = None) -> Signal:
    if minimum is None or maximum is None:
        minimum, maximum = _signal_limits(CanSignal("", name, start, length, signed, scale))
    return Signal(name=name, start=start, length=length, byte_order="little_endian", is_signed=signed,
                  conversion=BaseConversion.factory(scale=_num(scale), offset=0, choices=choices),
                  minimum=minimum, maximum=maximum, unit=unit or None, comment=_ascii(comment) or None,
                  receivers=[receiver])


#: published words that go on CAN bit by bit: schema name -> (signal name prefix, the bits)
_BIT_WORDS = {"status": ("status_", STATUS_BITS), "putaway_flags": ("putaway_", PUTAWAY_BITS)}


def _message_signals(m: CanMessage) -> list[Signal]:
    receiver = NODE_PLC if m.direction == "tx" else NODE_APPLIANCE
    out = [
        _dbc_signal(f"{m.key}_crc", CAN_CRC_START, CAN_CRC_LENGTH, receiver=receiver,
                    comment=f"CRC-8 SAE J1850 over data ID 0x{m.data_id:04X} (low byte first) and bytes 1..7"),
        _dbc_signal(f"{m.key}_counter", CAN_COUNTER_START, CAN_COUNTER_LENGTH, receiver=receiver,
                    comment="rolling counter, +1 per frame mod 16"),
    ]
    if m.direction == "tx":
        out.append(_dbc_signal(f"{m.key}_frame_tag", CAN_TAG_START, CAN_TAG_LENGTH, receiver=receiver,
                               comment="sequence mod 16: equal in frames that describe the same camera frame"))
    for name, sig in signals_of(m.key):
        if name in _BIT_WORDS:
            prefix, bits = _BIT_WORDS[name]
            for bit in bits:
                out.append(_dbc_signal(f"{prefix}{bit.name}", sig.start + bit.bit, 1, receiver=receiver,
                                       comment=bit.doc))
            continue
        if name in COMMANDS_BY_NAME:
            c = COMMANDS_BY_NAME[name]
            choices = dict(enumerate(c.choices)) if c.choices else None
            out.append(_dbc_signal(sig.name, sig.start, sig.length, signed=sig.signed, scale=sig.scale,
                                   unit=c.unit, minimum=_num(c.lo), maximum=_num(c.hi), comment=c.doc,
                                   receiver=receiver, choices=choices))
        else:
            p = PUBLISHED_BY_NAME[name]
            lo, hi = _signal_limits(sig)
            out.append(_dbc_signal(sig.name, sig.start, sig.length, signed=sig.signed, scale=sig.scale,
                                   unit=p.unit, minimum=lo, maximum=hi, comment=p.doc, receiver=receiver))
    return out


def build_database(base_id: int = DEFAULT_CAN_BASE_ID, period_ms: float = DEFAULT_CAN_PERIOD_MS) -> Database:
    """The cantools database of every palletd CAN message (also what the tests decode with)."""
    check_base_id(base_id)
    messages = []
    for m in CAN_MESSAGES:
        tx = m.direction == "tx"
        messages.append(Message(
            frame_id=base_id + m.offset, name=m.name, length=CAN_DLC, signals=_message_signals(m),
            senders=[NODE_APPLIANCE if tx else NODE_PLC], cycle_time=round(period_ms) if tx else None,
            comment=_ascii(f"{m.doc} E2E data ID 0x{m.data_id:04X}.")))
    nodes = [Node(NODE_APPLIANCE, comment="pallet pose appliance"), Node(NODE_PLC, comment="vehicle controller")]
    return Database(messages=messages, nodes=nodes, version=f"palletd-fieldbus-{SCHEMA_VERSION}")


def dbc_text(base_id: int = DEFAULT_CAN_BASE_ID, period_ms: float = DEFAULT_CAN_PERIOD_MS) -> str:
    """The DBC file as text, with LF line ends so git and the comparison test see stable bytes."""
    return build_database(base_id, period_ms).as_dbc_string().replace("\r\n", "\n")


# --- markdown -----------------------------------------------------------------------------------

_INTRO = """\
# Fieldbus interface (Modbus TCP and CAN)

<!-- Generated by `palletd fieldbus-map --markdown docs/fieldbus.md` from fieldbus/schema.py.
     Do not edit by hand: tests/test_fieldbus_generate.py fails when this file and the schema differ. -->

Schema version {version}. The same values are published on both buses, computed
from one frame result at a time. Units and frames are those of
[frames.md](frames.md): lengths in mm, angles in degrees, times in ms; poses in
the **vehicle frame** (x forward, y left, z up, origin at the fork centre on
the floor). **Physical value = raw integer × scale.** A value that does not fit
its type is saturated at the type's limit (counters and time stamps wrap).

## Validity and staleness

Read the status bits before any value: x, y, z, yaw, distance and the pockets
mean something only while `pose_valid` is 1, α only with `alpha_valid`, β only
with `beta_valid`. `result_age` counts frames since the last accepted
measurement (0 = measured in this very frame; saturates at 255), so a tracked
but coasting pose is visible.

When the appliance delivers no new result for longer than `stale_ms`
(default {stale_ms:g} ms, `[modbus]`/`[can]` in the config) — the loop stalled, the
camera stopped — both buses clear `pallet_found`, `pose_valid`, `tracked_valid`,
`alpha_valid`, `beta_valid` and `camera_ok` and set `stale`, whatever the
last result said. The values themselves keep their last content.
"""

_MODBUS = """\
## Modbus TCP

Server on `[modbus] host:port` (production `0.0.0.0:502`, demo `127.0.0.1:5020`),
unit id `[modbus] unit_id` (default 1). Requests to another unit id answer
exception 0x0B (gateway target failed to respond).

- Addresses are **0-based PDU addresses**. In the classic 1-based numbering
  input register *a* is 3x(*a*+1) (30001 + *a*), holding register *a* is
  4x(*a*+1) (40001 + *a*); with mbpoll use `-0`.
- 32-bit values take two registers, **high word first** (big-endian word
  order, "ABCD"; mbpoll `-B`). Signed values are two's complement.
- Published values are **input registers (FC4)**, addresses 0..{last_input}.
  Commands are **holding registers (FC3 read, FC6/FC16 write)**, addresses
  0..{last_holding}. Coils and discrete inputs are not used.
- Any address outside these blocks, including a read that runs past the end
  of a block, answers **ILLEGAL DATA ADDRESS (exception 2)**.
- **One read = one frame.** A block read is served from one frame result.
  `sequence` is at both ends of the block (registers 0 and {last_input}): read the
  whole block in one request (FC4, address 0, count {n_input}) and accept it only
  when both copies are equal. `sequence` increases by one per processed
  frame, so a repeated value means "no new frame since the last poll".
  It is also at register {schema1_last}, the end of schema 1's block: a PLC
  programmed for schema 1 reads 0..{schema1_last} (count {schema1_n}) and checks
  registers 0 and {schema1_last} as before; what schema 2 added lies after it. Likewise at
  register {schema2_last}, the end of schema 2's block (count {schema2_n}); schema 3's pallet type
  lies after it.
- An unknown function code answers ILLEGAL FUNCTION (exception 1), a read of
  more than 125 registers ILLEGAL DATA VALUE (exception 3).
- A connection that sends bytes that cannot be Modbus TCP (protocol id not 0,
  MBAP length outside 2..254) is closed at once, one that leaves a partial
  frame for 2 s is closed then; reconnect. Other connections are not affected.

### Input registers (FC4): published values

| address | 3x ref | name | type | scale | unit | meaning |
|---:|---:|---|---|---:|---|---|
"""

_STATUS = """
### Status word (input register 1)

| bit | mask | name | meaning |
|---:|---:|---|---|
"""

_PUTAWAY = """
### Put-away flags (input register 29)

Modes `rack` and `volume` (the `mode` command, issue 20): the beam, the bay and the drop
volume of this frame. Read them before `beam_x` … `seen_fraction`, which are 0 while their
flag is clear; in mode `pick` all are clear, and the pick flags of the status word are clear
in the other modes. A stale result clears the whole word. `volume_free` is never set on a
volume the camera saw less than `[putaway] min_seen_fraction` of: such a volume is unknown.

| bit | mask | name | meaning |
|---:|---:|---|---|
"""

_HOLDING = """
### Holding registers (FC3/FC6/FC16): commands

Every command register can be written alone (FC6) or together with others in
one FC16 request. A write is checked whole: if any value is outside its range
the request answers **ILLEGAL DATA VALUE (exception 3)** and **none** of its
values is applied; the previous values stay in force. Reads (FC3) return the
values in force, including those last set over CAN. Start-up values come from
the `[target]` section of the config; `enabled` starts at 1.

`reset` acts on a **0 → 1 change**: write 1 to request a reset (the track and
the α/β history are dropped), then 0 before requesting the next one. A PLC
that rewrites its whole output image every cycle can leave 1 written without
repeating the reset. `record` works the same way: each 0 → 1 change asks for one
incident recording (the last seconds of frames, written in the background to
`/var/lib/palletd/incidents/`; README "Incident recordings"). Both read back
as the value this bus last wrote.

| address | 4x ref | name | type | scale | unit | range | meaning |
|---:|---:|---|---|---:|---|---|---|
"""

_CAN = """
## CAN

`[can] interface`/`channel` (production `socketcan`/`can0`), classic CAN,
8-byte frames, 11-bit identifiers **`[can] base_id` + offset** (default base
0x{base:03X}; the table shows the default). Signals are **Intel (little-endian)**,
start bit counted from bit 0 of byte 0; the DBC file
[`fieldbus/palletd.dbc`](../fieldbus/palletd.dbc) has all of them (regenerate
for another base id with `palletd fieldbus-map --dbc FILE --config FILE`).

palletd sends every `palletd →` message every `[can] period_ms` (default
{period:g} ms); all frames of one cycle come from the same frame result and carry
the same **frame tag** (`sequence` mod 16, bits 12..15). At 500 kbit/s the
{n_tx} frames per cycle load the bus about {load:.0f} %. The time stamp is on Modbus only.

### End-to-end protection (both directions)

Every frame carries, AUTOSAR E2E style:

- byte 0: **CRC-8 SAE J1850** (polynomial 0x1D, initial value 0xFF, final XOR
  0xFF, not reflected; check value 0x4B for the ASCII bytes "123456789"),
  computed over the message's 16-bit **data ID** (low byte, then high byte)
  followed by bytes 1..7 of the frame;
- bits 8..11: a **rolling counter**, +1 per frame of that message, mod 16.

The PLC should drop a palletd frame whose CRC fails and treat a counter that
does not change as a stalled sender. palletd drops (and counts) a PLC frame
whose CRC fails or whose counter repeats the previous frame's, and refuses the
whole frame when any value is outside its range; the previous values stay.
`reset` and `record` act on a 0 → 1 change of the signal, as on Modbus (each bus
has its own edge, so a cyclic frame repeating 1 is one request).

### Messages

| id | message | direction | data ID | period | content |
|---|---|---|---|---|---|
"""


def _md_row(cells: list[object]) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |\n"


def _range_text(lo: float, hi: float, choices: tuple[str, ...] | None) -> str:
    if choices:
        return ", ".join(f"{i} = {name}" for i, name in enumerate(choices))
    return f"{_num(lo)} .. {_num(hi)}"


def markdown_text(base_id: int = DEFAULT_CAN_BASE_ID, period_ms: float = DEFAULT_CAN_PERIOD_MS) -> str:
    """docs/fieldbus.md: prose for PLC engineers and every table, from the schema."""
    check_base_id(base_id)
    n_input, n_holding = input_register_count(), holding_register_count()
    out = [_INTRO.format(version=SCHEMA_VERSION, stale_ms=DEFAULT_STALE_MS)]
    out.append("\n" + _MODBUS.format(last_input=n_input - 1, last_holding=n_holding - 1, n_input=n_input,
                                      schema1_last=SCHEMA1_LAST_INPUT, schema1_n=SCHEMA1_LAST_INPUT + 1,
                                      schema2_last=SCHEMA2_LAST_INPUT, schema2_n=SCHEMA2_LAST_INPUT + 1))
    rows = sorted(((reg, p) for p in PUBLISHED for reg in p.registers), key=lambda row: row[0])
    for reg, p in rows:
        words = TYPE_WORDS[p.type]
        addr = f"{reg}" if words == 1 else f"{reg}–{reg + words - 1}"
        ref = f"{30001 + reg}" if words == 1 else f"{30001 + reg}–{30001 + reg + words - 1}"
        out.append(_md_row([addr, ref, f"`{p.name}`", p.type, _num(p.scale), p.unit, p.doc]))
    out.append(_STATUS)
    for bit in STATUS_BITS:
        out.append(_md_row([bit.bit, f"0x{1 << bit.bit:04X}", f"`{bit.name}`", bit.doc]))
    out.append(_PUTAWAY)
    for bit in PUTAWAY_BITS:
        out.append(_md_row([bit.bit, f"0x{1 << bit.bit:04X}", f"`{bit.name}`", bit.doc]))
    out.append(_HOLDING)
    for c in COMMANDS:
        out.append(_md_row([c.register, 40001 + c.register, f"`{c.name}`", c.type, _num(c.scale), c.unit,
                            _range_text(c.lo, c.hi, c.choices), c.doc]))
    tx = [m for m in CAN_MESSAGES if m.direction == "tx"]
    bits_per_frame = 135  # 8-byte standard frame with worst-case stuffing
    load = 100.0 * len(tx) * bits_per_frame * (1000.0 / period_ms) / 500_000
    out.append(_CAN.format(base=base_id, period=period_ms, n_tx=len(tx), load=load))
    for m in CAN_MESSAGES:
        direction = "palletd → PLC" if m.direction == "tx" else "PLC → palletd"
        period = f"{_num(period_ms)} ms" if m.direction == "tx" else "on change or cyclic"
        out.append(_md_row([f"0x{base_id + m.offset:03X}", f"`{m.name}`", direction, f"0x{m.data_id:04X}",
                            period, m.doc]))
    out.append("\n### Signals\n\nStart bit and length in bits; `[lo .. hi]` is the command's allowed range.\n")
    for m in CAN_MESSAGES:
        out.append(f"\n#### 0x{base_id + m.offset:03X} `{m.name}`\n\n")
        out.append("| start | length | signal | type | scale | unit | meaning |\n|---:|---:|---|---|---:|---|---|\n")
        out.append(_md_row([CAN_CRC_START, CAN_CRC_LENGTH, f"`{m.key}_crc`", "uint8", 1, "", "E2E CRC-8"]))
        out.append(_md_row([CAN_COUNTER_START, CAN_COUNTER_LENGTH, f"`{m.key}_counter`", "uint4", 1, "",
                            "rolling counter"]))
        if m.direction == "tx":
            out.append(_md_row([CAN_TAG_START, CAN_TAG_LENGTH, f"`{m.key}_frame_tag`", "uint4", 1, "",
                                "sequence mod 16"]))
        for name, sig in signals_of(m.key):
            kind = f"{'int' if sig.signed else 'uint'}{sig.length}"
            if name in _BIT_WORDS:
                prefix, bits = _BIT_WORDS[name]
                for bit in bits:
                    out.append(_md_row([sig.start + bit.bit, 1, f"`{prefix}{bit.name}`", "bit", 1, "", bit.doc]))
                continue
            if name in COMMANDS_BY_NAME:
                c = COMMANDS_BY_NAME[name]
                meaning = f"{c.doc} [{_range_text(c.lo, c.hi, c.choices)}]"
                out.append(_md_row([sig.start, sig.length, f"`{sig.name}`", kind, _num(sig.scale), c.unit, meaning]))
            else:
                p = PUBLISHED_BY_NAME[name]
                out.append(_md_row([sig.start, sig.length, f"`{sig.name}`", kind, _num(sig.scale), p.unit, p.doc]))
    out.append(_OUTRO)
    return "".join(out)


_OUTRO = """
## Scales differ between the buses

Modbus has room for 0.1 mm and 32-bit lengths; a CAN frame has 52 payload
bits, so lengths go as int16 mm there (±32.7 m), `fps` as 0.5 steps and
`result_age`/`pallets_seen` as uint8. The value is the same; only the
resolution differs. The DBC carries each signal's own scale.
"""
