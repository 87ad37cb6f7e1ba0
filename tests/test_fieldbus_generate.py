"""The committed DBC and register map must be what the schema generates today."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cantools

from appliance.snapshot import Snapshot
from fieldbus import schema
from fieldbus.encode import encode_can, published_values
from fieldbus.generate import build_database, dbc_text, markdown_text

REPO = Path(__file__).resolve().parents[1]
DBC = REPO / "fieldbus" / "palletd.dbc"
MARKDOWN = REPO / "docs" / "fieldbus.md"
REGENERATE = "run `palletd fieldbus-map --dbc fieldbus/palletd.dbc` and `--markdown docs/fieldbus.md`"


def test_committed_dbc_is_up_to_date(tmp_path: Path) -> None:
    out = tmp_path / "palletd.dbc"
    proc = subprocess.run([sys.executable, "-m", "appliance.cli", "fieldbus-map", "--dbc", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert out.read_bytes() == dbc_text().encode("ascii")
    assert DBC.read_bytes() == out.read_bytes(), f"fieldbus/palletd.dbc is stale: {REGENERATE}"


def test_committed_markdown_is_up_to_date(tmp_path: Path) -> None:
    out = tmp_path / "fieldbus.md"
    proc = subprocess.run([sys.executable, "-m", "appliance.cli", "fieldbus-map", "--markdown", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert out.read_bytes() == markdown_text().encode("utf-8")
    assert MARKDOWN.read_bytes() == out.read_bytes(), f"docs/fieldbus.md is stale: {REGENERATE}"


def test_markdown_lists_every_register_and_signal() -> None:
    text = markdown_text()
    for p in schema.PUBLISHED:
        assert f"`{p.name}`" in text
        if p.can and p.name not in ("status", "putaway_flags"):  # the flag bytes are listed bit by bit
            assert f"`{p.can.name}`" in text
    for bit in schema.STATUS_BITS:
        assert f"`{bit.name}`" in text and f"`status_{bit.name}`" in text
    for bit in schema.PUTAWAY_BITS:
        assert f"`{bit.name}`" in text and f"`putaway_{bit.name}`" in text
    for c in schema.COMMANDS:
        assert f"`{c.name}`" in text and f"`{c.can.name}`" in text


def test_committed_dbc_parses_and_decodes_our_frames() -> None:
    db = cantools.database.load_file(str(DBC))
    assert [m.frame_id for m in db.messages] == [schema.DEFAULT_CAN_BASE_ID + m.offset for m in schema.CAN_MESSAGES]
    snap = Snapshot(sequence=5, pose_valid=True, yaw_deg=-2.5, alpha_deg=1.25, beta_deg=93.75)
    data = encode_can(schema.MESSAGES_BY_KEY["angles"], published_values(snap), counter=1, sequence=5)
    decoded = db.decode_message(schema.DEFAULT_CAN_BASE_ID + 2, data)
    assert decoded["angles_yaw"] == -2.5 and decoded["angles_alpha"] == 1.25 and decoded["angles_beta"] == 93.75
    assert decoded["angles_counter"] == 1 and decoded["angles_frame_tag"] == 5


def test_dbc_for_another_base_id_moves_every_identifier() -> None:
    db = build_database(base_id=0x500, period_ms=50)
    assert db.get_message_by_name("PALLETD_Status").frame_id == 0x500
    assert db.get_message_by_name("PLC_Odometry").frame_id == 0x512
    assert db.get_message_by_name("PALLETD_Pose").cycle_time == 50


def test_cli_takes_base_id_and_period_from_a_config_and_refuses_ids_beyond_11_bits(tmp_path: Path) -> None:
    good = tmp_path / "good.toml"
    good.write_text("[can]\nbase_id = 0x500\nperiod_ms = 50.0\n", encoding="utf-8")
    proc = subprocess.run([sys.executable, "-m", "appliance.cli", "fieldbus-map", "--dbc", "-", "--config", str(good)],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == dbc_text(0x500, 50.0)
    bad = tmp_path / "bad.toml"
    bad.write_text("[can]\nbase_id = 0x7F0\n", encoding="utf-8")
    proc = subprocess.run([sys.executable, "-m", "appliance.cli", "fieldbus-map", "--markdown", "--config", str(bad)],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "exceed 11 bits" in proc.stderr
