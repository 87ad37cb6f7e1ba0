"""Snapshot → Modbus register image and CAN payloads, and the way back for commands.

Everything here is a pure function of the schema tables, so the Modbus
server, the CAN publisher and the tests share one encoder and one decoder.
The E2E check (CRC-8 SAE J1850 over a data ID and the payload, as AUTOSAR E2E
profiles do) lives here too, because the PLC side must compute exactly the
same bytes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from appliance.snapshot import Snapshot
from fieldbus.schema import (
    CAN_COUNTER_LENGTH,
    CAN_COUNTER_START,
    CAN_CRC_START,
    CAN_DLC,
    CAN_TAG_LENGTH,
    CAN_TAG_START,
    COMMANDS,
    PUBLISHED,
    PUTAWAY_BITS,
    STATUS_BITS,
    TYPE_RANGES,
    TYPE_WORDS,
    CanMessage,
    CanSignal,
    input_register_count,
    signals_of,
)


def _crc8_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_TABLE = _crc8_table()


def crc8_j1850(data: bytes, crc: int = 0xFF) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, init 0xFF, final XOR 0xFF, not reflected); "123456789" → 0x4B.

    The AUTOSAR ``Crc_CalculateCRC8`` every PLC library with E2E support
    already has, so the PLC needs no custom code to check our frames.
    """
    for byte in data:
        crc = _CRC8_TABLE[crc ^ byte]
    return crc ^ 0xFF


def e2e_crc(data_id: int, payload: bytes) -> int:
    """The CRC of one frame: over the data ID (low byte, high byte) then payload bytes 1..7.

    Byte 0 (the CRC itself) is excluded. Including the data ID means a frame
    that arrives under the wrong identifier, or a frame of another message
    with valid-looking bytes, fails the check.
    """
    return crc8_j1850(bytes((data_id & 0xFF, (data_id >> 8) & 0xFF)) + bytes(payload[1:]))


def to_raw(value: float, scale: float, lo: int, hi: int, wrap: bool = False) -> int:
    """Physical value → raw integer in ``lo..hi``: rounded, saturated (or wrapped for counters).

    NaN becomes 0 and ±inf the limits, so a bad float can never raise in a
    publisher thread or spill into the neighbouring register.
    """
    if isinstance(value, bool):
        value = int(value)
    if isinstance(value, float) and not math.isfinite(value):
        if math.isnan(value) or wrap:
            return 0
        return hi if value > 0 else lo
    raw = round(value / scale) if scale != 1 else round(value)
    if wrap:
        span = hi - lo + 1
        return (raw - lo) % span + lo
    return min(max(raw, lo), hi)


def is_stale(snap: Snapshot, now_s: float, stale_s: float) -> bool:
    """True when the latest snapshot is older than ``stale_s`` (the loop stalled or the camera stopped)."""
    return now_s - snap.made_s > stale_s


def status_word(snap: Snapshot, stale: bool) -> int:
    """The status bits of one snapshot; a stale one keeps only ``fault`` and gains ``stale``.

    camera_ok is cleared too when stale: with no new frame the fieldbus has
    no evidence that the camera still works.
    """
    word = 0
    for bit in STATUS_BITS:
        if bit.name == "stale":
            on = stale
        elif stale and bit.name != "fault":
            on = False
        else:
            on = bool(getattr(snap, bit.name))
        word |= int(on) << bit.bit
    return word


def putaway_word(snap: Snapshot, stale: bool) -> int:
    """The put-away flags of one snapshot; a stale one has none (no new frame: nothing is known to be free)."""
    if stale:
        return 0
    word = 0
    for bit in PUTAWAY_BITS:
        word |= int(bool(getattr(snap, bit.name))) << bit.bit
    return word


def published_values(snap: Snapshot, stale: bool = False) -> dict[str, float]:
    """Physical value of every published field of one snapshot (schema names)."""
    values: dict[str, float] = {}
    for p in PUBLISHED:
        if p.name == "status":
            values[p.name] = status_word(snap, stale)
        elif p.name == "putaway_flags":
            values[p.name] = putaway_word(snap, stale)
        else:
            values[p.name] = getattr(snap, p.attr)
    return values


def _words(raw: int, type_: str) -> list[int]:
    if TYPE_WORDS[type_] == 1:
        return [raw & 0xFFFF]
    raw &= 0xFFFF_FFFF
    return [raw >> 16, raw & 0xFFFF]  # high word first


def encode_input_registers(snap: Snapshot, stale: bool = False) -> tuple[int, ...]:
    """The whole input-register block (uint16 words) from one snapshot.

    The Modbus server serves every read from one such image, so a block read
    can never combine two frames.
    """
    image = [0] * input_register_count()
    values = published_values(snap, stale)
    for p in PUBLISHED:
        lo, hi = TYPE_RANGES[p.type]
        words = _words(to_raw(values[p.name], p.scale, lo, hi, p.wrap), p.type)
        for reg in p.registers:
            image[reg:reg + len(words)] = words
    return tuple(image)


def signed(word: int, bits: int) -> int:
    """Two's complement interpretation of an unsigned ``bits``-wide integer."""
    return word - (1 << bits) if word & (1 << (bits - 1)) else word


def decode_input_registers(image: Sequence[int]) -> dict[str, float]:
    """Physical values from an input-register image (the reference decoder a PLC implements)."""
    out: dict[str, float] = {}
    for p in PUBLISHED:
        reg = p.registers[0]
        raw = image[reg] if TYPE_WORDS[p.type] == 1 else (image[reg] << 16) | image[reg + 1]
        if p.type.startswith("int"):
            raw = signed(raw, 16 * TYPE_WORDS[p.type])
        out[p.name] = raw * p.scale if p.scale != 1 else raw
    return out


def _signal_range(sig: CanSignal) -> tuple[int, int]:
    if sig.signed:
        return -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    return 0, (1 << sig.length) - 1


def _put(payload: int, start: int, length: int, raw: int) -> int:
    mask = (1 << length) - 1
    return (payload & ~(mask << start)) | ((raw & mask) << start)


def _get(payload: int, start: int, length: int) -> int:
    return (payload >> start) & ((1 << length) - 1)


def encode_can(message: CanMessage, values: Mapping[str, float], counter: int, sequence: int = 0) -> bytes:
    """One 8-byte frame: the message's signals from ``values`` plus counter, frame tag and CRC."""
    payload = 0
    for name, sig in signals_of(message.key):
        if name not in values:
            continue
        lo, hi = _signal_range(sig)
        wrap = name == "sequence"
        payload = _put(payload, sig.start, sig.length, to_raw(values[name], sig.scale, lo, hi, wrap))
    payload = _put(payload, CAN_COUNTER_START, CAN_COUNTER_LENGTH, counter)
    if message.direction == "tx":
        payload = _put(payload, CAN_TAG_START, CAN_TAG_LENGTH, sequence)
    data = bytearray(payload.to_bytes(CAN_DLC, "little"))
    data[CAN_CRC_START // 8] = e2e_crc(message.data_id, bytes(data))
    return bytes(data)


def can_counter(data: bytes) -> int:
    """The rolling counter of a frame."""
    return _get(int.from_bytes(data, "little"), CAN_COUNTER_START, CAN_COUNTER_LENGTH)


def check_can_crc(message: CanMessage, data: bytes) -> bool:
    """True when the frame is 8 bytes and its CRC byte matches the rest."""
    return len(data) == CAN_DLC and data[CAN_CRC_START // 8] == e2e_crc(message.data_id, data)


def decode_can_raw(message: CanMessage, data: bytes) -> dict[str, int]:
    """Raw (sign-extended) integer of every signal of a frame, by schema name."""
    payload = int.from_bytes(bytes(data).ljust(CAN_DLC, b"\0"), "little")
    out: dict[str, int] = {}
    for name, sig in signals_of(message.key):
        raw = _get(payload, sig.start, sig.length)
        out[name] = signed(raw, sig.length) if sig.signed else raw
    return out


def command_raw_from_can(message: CanMessage, data: bytes) -> dict[str, int]:
    """Command values of a received frame in Modbus raw units (what CommandBox.apply validates).

    CAN and Modbus scales of a command may differ; converting here lets one
    validator serve both buses.
    """
    out: dict[str, int] = {}
    by_name = {c.name: c for c in COMMANDS}
    for name, raw in decode_can_raw(message, data).items():
        cmd = by_name[name]
        out[name] = raw if cmd.can.scale == cmd.scale else round(raw * cmd.can.scale / cmd.scale)
    return out
