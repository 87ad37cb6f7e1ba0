"""Which pallet is the target: the one rule set for the estimator (per frame) and the tracker.

Both call :func:`choose` with each pallet's position as (forward, left) in mm
— the level camera frame gives forward = z, left = −x; the vehicle frame
gives forward = x, left = y — so a rule means the same thing everywhere:

- ``forward`` (default): nearest the forward axis (smallest |left|);
- ``nearest``: smallest horizontal distance;
- ``leftmost`` / ``rightmost``: largest / smallest left;
- ``index``: the n-th counted from the left (0 = leftmost);
- ``expected``: nearest an expected (distance, lateral) position, and only
  within ``tolerance_mm`` of it (like ifm's depthHint) — else no target.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from appliance.settings import TargetSettings


def choose(points: Sequence[tuple[float, float]], rule: TargetSettings) -> int | None:
    """Index of the target among (forward_mm, left_mm) points, or None."""
    if not points:
        return None
    idx = range(len(points))
    if rule.rule == "nearest":
        return min(idx, key=lambda i: math.hypot(*points[i]))
    if rule.rule == "leftmost":
        return max(idx, key=lambda i: points[i][1])
    if rule.rule == "rightmost":
        return min(idx, key=lambda i: points[i][1])
    if rule.rule == "index":
        order = sorted(idx, key=lambda i: -points[i][1])
        return order[rule.index] if rule.index < len(order) else None
    if rule.rule == "expected":
        def miss(i: int) -> float:
            return math.hypot(points[i][0] - rule.expected_distance_mm, points[i][1] - rule.expected_lateral_mm)
        best = min(idx, key=miss)
        return best if miss(best) <= rule.tolerance_mm else None
    return min(idx, key=lambda i: abs(points[i][1]))


def preference(points: Sequence[tuple[float, float]], rule: TargetSettings) -> list[float] | None:
    """Each point's distance (mm) from what the rule wants — lower is preferred, the rule's choice has the lowest
    — for comparing two candidates by a margin; None for ``index``, which counts pallets and has no distance."""
    if rule.rule == "nearest":
        return [math.hypot(*p) for p in points]
    if rule.rule == "leftmost":
        return [-p[1] for p in points]
    if rule.rule == "rightmost":
        return [p[1] for p in points]
    if rule.rule == "index":
        return None
    if rule.rule == "expected":
        return [math.hypot(p[0] - rule.expected_distance_mm, p[1] - rule.expected_lateral_mm) for p in points]
    return [abs(p[1]) for p in points]
