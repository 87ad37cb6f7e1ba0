"""Outlier checks for α/β and the saturating result age."""

from __future__ import annotations

from appliance.flags import OutlierCheck, ResultAge


def test_outlier_check_flags_a_jump_and_recovers() -> None:
    chk = OutlierCheck(limit=2.0, history=5, warmup=3)
    assert [chk.check(v) for v in (1.0, 1.1, 0.9)] == [False, False, True]
    assert chk.check(1.2)
    assert not chk.check(9.0)          # sporadic error
    assert chk.check(1.0)              # back to normal
    # a persistent change is accepted again after the history has turned over
    results = [chk.check(20.0) for _ in range(9)]
    assert results[0] is False and results[-1] is True


def test_result_age_counts_and_saturates() -> None:
    age = ResultAge()
    assert age.value == 255
    assert age.step(True) == 0
    assert [age.step(False) for _ in range(3)] == [1, 2, 3]
    for _ in range(400):
        age.step(False)
    assert age.value == 255
    assert age.step(True) == 0
