"""Validity flags and counters the PLC acts on.

``alpha_valid``/``beta_valid`` follow seed 003 ch. 7: a value that differs
greatly from its recent values is an outlier and reads invalid, even though a
track exists. ``result_age`` counts frames since the last accepted
measurement and saturates at 255, as ifm's PLC interface does, so a PLC can
tell "fresh" from "coasting" with one byte.
"""

from __future__ import annotations

from collections import deque
from statistics import median


class OutlierCheck:
    """A value is valid when within ``limit`` of the median of the last valid ones.

    The first ``warmup`` values after a reset are accepted to seed the history
    but read invalid until the history holds ``warmup`` values.
    """

    def __init__(self, limit: float, history: int = 7, warmup: int = 3) -> None:
        self.limit = limit
        self.warmup = warmup
        self._recent: deque[float] = deque(maxlen=history)
        self._rejected_in_row = 0

    def reset(self) -> None:
        self._recent.clear()
        self._rejected_in_row = 0

    def check(self, value: float) -> bool:
        if len(self._recent) < self.warmup:
            self._recent.append(value)
            return len(self._recent) >= self.warmup
        if abs(value - median(self._recent)) <= self.limit:
            self._recent.append(value)
            self._rejected_in_row = 0
            return True
        self._rejected_in_row += 1
        if self._rejected_in_row >= self._recent.maxlen:  # a real change, not an outlier: start over
            self.reset()
        return False


class ResultAge:
    """Frames since the last accepted measurement, saturating at 255."""

    def __init__(self) -> None:
        self.value = 255

    def step(self, accepted: bool) -> int:
        self.value = 0 if accepted else min(self.value + 1, 255)
        return self.value
