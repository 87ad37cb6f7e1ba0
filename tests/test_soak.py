"""The soak benchmark's short mode, as CI runs it: the whole loop with both buses attached.

Only what does not depend on the machine's speed is asserted: every frame
requested was processed, clients were served whole frames, no descriptor
leaked. The timing and memory figures are printed for the reader.
"""

from __future__ import annotations

from benchmarks.soak import WARMUP_FRAMES, soak, table


def test_short_soak_serves_both_buses_and_leaks_no_descriptors() -> None:
    r = soak(WARMUP_FRAMES + 60)
    print("\n" + table(r, short=True))
    assert r["frames_processed"] == WARMUP_FRAMES + 60
    assert r["frame_errors"] == 0
    assert r["modbus_reads"] > 0 and r["modbus_errors"] == 0 and r["modbus_mixed_frames"] == 0
    assert r["can_frames_received"] > 0
    assert r["fds_end"] == r["fds_start"]
    assert [n for n, _ in r["rss_series_mb"]] == [WARMUP_FRAMES]          # sampled at warm-up, then every 1000
