"""The soak benchmark's short mode, as CI runs it: the whole loop with both buses attached.

Only what does not depend on the machine's speed is asserted: every frame
requested was processed, clients were served whole frames, no descriptor
leaked. The timing and memory figures are printed for the reader.
"""

from __future__ import annotations

from benchmarks.soak import SHORT_WARMUP_FRAMES, rss_slope, soak, table


def test_short_soak_serves_both_buses_and_leaks_no_descriptors() -> None:
    r = soak(2 * SHORT_WARMUP_FRAMES + 20, warmup=SHORT_WARMUP_FRAMES)   # a warm-up is at most half a run
    print("\n" + table(r, short=True))
    assert r["frames_processed"] == 2 * SHORT_WARMUP_FRAMES + 20
    assert r["frame_errors"] == 0
    assert r["modbus_reads"] > 0 and r["modbus_errors"] == 0 and r["modbus_mixed_frames"] == 0
    assert r["can_frames_received"] > 0
    assert r["fds_end"] == r["fds_start"]
    assert [n for n, _ in r["rss_series_mb"]] == [SHORT_WARMUP_FRAMES]    # sampled at warm-up, then every 1000
    assert r["warmup_frames"] == SHORT_WARMUP_FRAMES and r["rss_slope_mb_per_10k_frames"] is None


def test_rss_slope_tells_a_leak_from_a_step() -> None:
    """A step before the warm-up mark is no slope; a steady growth after it is, per 10 000 frames."""
    step = [(100, 170.0), (1000, 173.0), (2000, 174.0), (3000, 174.0), (4000, 174.0), (5000, 174.0)]
    assert rss_slope(step, 2000) == 0.0
    leak = [(2000, 174.0), (3000, 174.5), (4000, 175.0), (5000, 175.5)]
    assert rss_slope(leak, 2000) == 5.0
    assert rss_slope(leak[:2], 2000) is None
