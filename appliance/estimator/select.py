"""Step 11: several pallets — merge duplicates and choose the target (issue 3 §11).

Overlapping slices see the same pallet several times; candidates whose poses
lie within ``MERGE_MM`` of each other are one pallet, and the best is kept.
The target rule comes from :class:`~appliance.settings.TargetSettings`:
``forward`` (nearest the camera's forward axis, the default), ``nearest``,
``leftmost``, ``rightmost``, ``expected`` (nearest an expected position within
a tolerance, like ifm's depthHint) or ``index`` (the n-th from the left).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TypeVar

from appliance import target_rule
from appliance.geometry import PalletPose
from appliance.settings import TargetSettings

#: two candidates closer than this (x, z) are the same pallet
MERGE_MM = 150.0

T = TypeVar("T")


def merge(items: Sequence[T], pose_of: Callable[[T], PalletPose], better: Callable[[T], float]) -> list[T]:
    """One item per pallet: the best (lowest ``better``) of those within MERGE_MM of each other."""
    out: list[T] = []
    for item in sorted(items, key=better):
        p = pose_of(item)
        if not any(same_pallet(p, pose_of(o)) for o in out):
            out.append(item)
    return out


def same_pallet(a: PalletPose, b: PalletPose) -> bool:
    """Whether two level-frame poses are one pallet (closer than ``MERGE_MM`` in x, z)."""
    return math.hypot(a.x_mm - b.x_mm, a.z_mm - b.z_mm) < MERGE_MM


def choose(poses: Sequence[PalletPose], rule: TargetSettings) -> int | None:
    """Index of the target among accepted level-frame poses under the rule (None: no target)."""
    return target_rule.choose([(p.z_mm, -p.x_mm) for p in poses], rule)
