"""The schema, the encoders and the command validation, without any network."""

from __future__ import annotations

import math
from dataclasses import fields

import pytest

from appliance.settings import TARGET_RULES, TargetSettings
from appliance.snapshot import Snapshot
from fieldbus import schema
from fieldbus.commands import TARGET_FIELDS, CommandBox, CommandRefusedError, Commands
from fieldbus.encode import (
    check_can_crc,
    crc8_j1850,
    decode_can_raw,
    decode_input_registers,
    e2e_crc,
    encode_can,
    encode_input_registers,
    published_values,
    status_word,
    to_raw,
)


def test_crc8_matches_the_autosar_j1850_check_value() -> None:
    # AUTOSAR SWS CRC Library, Crc_CalculateCRC8: check "123456789" = 0x4B, and 0x00 x4 = 0x59
    assert crc8_j1850(b"123456789") == 0x4B
    assert crc8_j1850(bytes(4)) == 0x59
    assert crc8_j1850(b"\xf2\x01\x83") == 0x37


def test_schema_is_consistent_and_covers_every_snapshot_value() -> None:
    schema.check_schema()
    published_attrs = {p.attr for p in schema.PUBLISHED if p.attr} | {b.name for b in schema.STATUS_BITS} | \
        {b.name for b in schema.PUTAWAY_BITS}
    snapshot_attrs = {f.name for f in fields(Snapshot)}
    # every Snapshot field is on the bus except bookkeeping that means nothing to a PLC
    assert snapshot_attrs - published_attrs == {"frame", "reason", "made_s"}
    assert published_attrs - snapshot_attrs == {"stale"}  # computed by the fieldbus itself
    # every command is a field of Commands, or of the TargetSettings embedded in it under its bus name
    command_attrs = {c.name for c in schema.COMMANDS} - set(schema.EDGE_COMMANDS)
    assert command_attrs - set(TARGET_FIELDS) <= {f.name for f in fields(Commands)}
    assert set(TARGET_FIELDS) <= command_attrs
    assert set(TARGET_FIELDS.values()) == {f.name for f in fields(TargetSettings)}


def test_input_image_has_sequence_at_both_ends_and_the_documented_raw_values() -> None:
    snap = Snapshot(sequence=65537, pallet_found=True, pose_valid=True, camera_ok=True, result_age=3,
                    timestamp_ms=4_294_967_296.0 + 12.0, x_mm=1234.56, y_mm=-250.04, z_mm=72.0,
                    yaw_deg=-1.234, alpha_deg=2.5, beta_deg=91.25, distance_mm=1260.5, quality=3.217,
                    pallets_seen=2, left_pocket_x_mm=1234.0, left_pocket_y_mm=120.0, right_pocket_x_mm=1234.0,
                    right_pocket_y_mm=-120.0, latency_ms=41.26, fps=29.97, pallet_type=5, type_unclear=True)
    image = encode_input_registers(snap)
    assert len(image) == schema.input_register_count() == 50
    # 65537 mod 65536; 28, 46: the ends of schema 1's and schema 2's blocks (a PLC programmed for either reads on)
    assert image[0] == image[28] == image[46] == image[49] == 1
    assert image[1] == 0b10_0011  # pallet_found, pose_valid, camera_ok
    assert image[2] == 3 and image[3] == 2
    assert (image[4], image[5]) == (0, 12)  # wrapped mod 2^32
    assert (image[6] << 16 | image[7]) == 12346  # 0.1 mm
    assert (image[8] << 16 | image[9]) == (-2500) & 0xFFFF_FFFF  # two's complement, high word first
    assert image[12] == (-123) & 0xFFFF and image[13] == 250 and image[14] == 9125
    assert image[15] == 322 and (image[16] << 16 | image[17]) == 12605
    assert image[26] == 413 and image[27] == 2997
    decoded = decode_input_registers(image)
    assert decoded["x"] == pytest.approx(1234.6) and decoded["y"] == pytest.approx(-250.0)
    assert decoded["beta"] == pytest.approx(91.25)
    assert image[29:47] == (0, 0, 255, *([0] * 14), 1)   # pick mode: no put-away flag, age saturated
    assert image[47:49] == (5, 1)                          # schema 3: the pallet type and type_unclear


def test_putaway_registers_carry_their_flags_and_clear_when_stale() -> None:
    snap = Snapshot(sequence=7, camera_ok=True, mode=2, beam_valid=True, width_valid=True, volume_valid=True,
                    volume_free=True, putaway_age=0, beam_x_mm=1523.46, beam_z_mm=1210.0, beam_yaw_deg=-1.5,
                    clear_width_mm=1080.4, drop_x_mm=1473.4, drop_y_mm=-2.5, drop_z_mm=1260.0, volume_points=0,
                    seen_fraction=0.8731)
    image = encode_input_registers(snap)
    assert image[29] == 2 and image[30] == 0b1111 and image[31] == 0
    assert (image[32] << 16 | image[33]) == 15235 and (image[34] << 16 | image[35]) == 12100
    assert image[36] == (-150) & 0xFFFF and image[37] == 1080 and image[45] == 873
    assert (image[40] << 16 | image[41]) == (-25) & 0xFFFF_FFFF
    stale = encode_input_registers(snap, stale=True)
    assert stale[30] == 0 and stale[1] & (1 << 7)        # no put-away flag survives a stale loop
    gone = encode_input_registers(snap.invalidated("stopping"))
    assert gone[30] == 0 and gone[32:36] == image[32:36]  # values kept, flags cleared


def test_values_saturate_and_bad_floats_never_raise() -> None:
    assert to_raw(1e9, 0.01, -32768, 32767) == 32767
    assert to_raw(-1e9, 0.01, -32768, 32767) == -32768
    assert to_raw(math.nan, 0.1, -100, 100) == 0
    assert to_raw(math.inf, 0.1, -100, 100) == 100
    assert to_raw(70000, 1, 0, 65535, wrap=True) == 70000 - 65536
    image = encode_input_registers(Snapshot(x_mm=math.nan, yaw_deg=1e6, distance_mm=-5.0))
    assert image[6:8] == (0, 0) and image[12] == 32767 and image[16:18] == (0, 0)


def test_stale_snapshot_clears_valid_flags_and_sets_the_stale_bit() -> None:
    snap = Snapshot(pallet_found=True, pose_valid=True, tracked_valid=True, alpha_valid=True, beta_valid=True,
                    camera_ok=True, fault=True)
    assert status_word(snap, stale=False) == 0x7F
    assert status_word(snap, stale=True) == 0x80 | 0x40  # only fault survives, stale set


def test_can_frame_round_trip_crc_and_counter() -> None:
    pose = schema.MESSAGES_BY_KEY["pose"]
    values = published_values(Snapshot(sequence=33, x_mm=1500.4, y_mm=-20.6, z_mm=72.0))
    data = encode_can(pose, values, counter=9, sequence=33)
    assert len(data) == 8 and check_can_crc(pose, data)
    assert data[1] == (33 % 16) << 4 | 9
    assert decode_can_raw(pose, data) == {"x": 1500, "y": -21, "z": 72}
    assert data[0] == e2e_crc(pose.data_id, data)
    corrupted = bytes([data[0], data[1], data[2] ^ 0x01, *data[3:]])
    assert not check_can_crc(pose, corrupted)
    # the same bytes under another message's data ID fail: a frame on the wrong identifier is caught
    assert not check_can_crc(schema.MESSAGES_BY_KEY["angles"], data)


def test_command_box_applies_whole_writes_and_refuses_out_of_range_keeping_values() -> None:
    box = CommandBox(Commands.from_settings(TargetSettings()), pallet_types=2)
    cmds = box.apply("modbus", {"expected_distance_mm": 1500, "expected_lateral_mm": -300})
    assert (cmds.target.expected_distance_mm, cmds.target.expected_lateral_mm) == (1500.0, -300.0)
    with pytest.raises(CommandRefusedError):
        box.apply("modbus", {"expected_distance_mm": 1600, "tolerance_mm": 0})  # tolerance below 1 mm
    assert box.latest().target.expected_distance_mm == 1500.0 and box.latest().target.tolerance_mm == 300.0
    with pytest.raises(CommandRefusedError):
        box.apply("can", {"pallet_type": 2})  # only two types configured
    assert box.refused == 2 and "pallet_type" in box.last_refusal
    assert box.apply("modbus", {"target_rule": TARGET_RULES.index("expected")}).target.rule == "expected"
    assert box.apply("modbus", {"yaw_rate_deg_s": -1234}).yaw_rate_deg_s == pytest.approx(-12.34)
    assert box.latest().odometry_s > 0


def test_reset_counts_rising_edges_per_source() -> None:
    box = CommandBox()
    for level in (1, 1, 0, 1):
        box.apply("modbus", {"reset": level})
    assert box.latest().reset_count == 2
    box.apply("can", {"reset": 1})  # the CAN signal has its own edge
    assert box.latest().reset_count == 3
    assert box.reset_level("modbus") == 1


def test_record_counts_rising_edges_per_source_independently_of_reset() -> None:
    """``record`` is an edge command like ``reset``: a level held at 1 (a PLC rewriting its whole image every
    cycle) is one request; each bus has its own edge; the two commands never bump each other's counter."""
    box = CommandBox()
    for level in (1, 1, 1, 0, 1):
        box.apply("modbus", {"record": level})
    assert box.latest().record_count == 2 and box.latest().reset_count == 0
    box.apply("can", {"record": 1, "reset": 0})
    assert box.latest().record_count == 3
    assert box.edge_level("modbus", "record") == 1 and box.edge_level("modbus", "reset") == 0
    with pytest.raises(CommandRefusedError):
        box.apply("modbus", {"record": 2})
    assert box.latest().record_count == 3
    assert schema.COMMANDS_BY_NAME["record"].can.message == "command"
