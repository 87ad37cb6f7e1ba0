"""Step 11: several pallets — merge duplicates and choose the target (issue 3 §11).

Overlapping slices see the same pallet several times; candidates whose poses
lie within ``MERGE_MM`` of each other horizontally (and within ``MERGE_HEIGHT_MM``
in height: the faces of a stack share their x and z) are one pallet, and the best
is kept. The target rule comes from :class:`~appliance.settings.TargetSettings`:
``forward`` (nearest the camera's forward axis, the default), ``nearest``,
``leftmost``, ``rightmost``, ``expected`` (nearest an expected position within
a tolerance, like ifm's depthHint) or ``index`` (the n-th from the left).

Two rules come before and after the target rule (issue 16):

- stacks (rule-independent, :func:`stacked`): a pallet standing on another found
  pallet (:func:`appliance.target_rule.on_another`: within a face width, about
  one pallet height higher) is never the target; the stack's bottom pallet is.
  Where no candidate holds the bottom pallet, a probe of the face pattern under
  the chosen one (:func:`pallet_under`) says it stands on one: ``target_unclear``.
- ``target_unclear`` (:func:`unclear`): the chosen accepted pallet is not reported
  as the target while a *partly found* pallet — a candidate the quality gate
  rejected for evidence (``PARTLY_FOUND``: low Q, pockets not seen), not for a pose
  no pallet has (yaw beyond the limit, out of range, below the floor, no cloud) —
  is preferred by the rule by more than ``MERGE_MM`` (its rough pose: where its
  pockets were found), or is the pallet the chosen one stands on. For the
  tracked target (the caller's focus) the same holds beyond the tracker's switch
  margin: a tracked neighbour is let go where a pallet nearer the axis shows.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TypeVar

import numpy as np

from appliance import target_rule
from appliance.estimator import face_plane
from appliance.estimator.level import LevelView, level_points
from appliance.geometry import PalletPose, project_uv
from appliance.pallet_types import PalletType
from appliance.settings import TargetSettings

#: two candidates closer than this (x, z) are the same pallet ...
MERGE_MM = 150.0
#: ... when their heights differ by less than this (a stack's faces are one pallet height apart: 144 mm for an EPAL)
MERGE_HEIGHT_MM = 70.0
#: the gate's reasons that leave a pallet *partly found*: its pose is one a pallet may have (in range, yaw within
#: the limit, on the floor, converged or not judged that far), the evidence for it fell short
PARTLY_FOUND = frozenset({"low_quality", "pockets_unseen", "pockets_missing"})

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
    """Whether two level-frame poses are one pallet (closer than ``MERGE_MM`` in x, z and ``MERGE_HEIGHT_MM`` in y)."""
    return same_column(a, b) and abs(a.y_mm - b.y_mm) < MERGE_HEIGHT_MM


def same_column(a: PalletPose, b: PalletPose) -> bool:
    """Whether two level-frame poses stand at one place, at any height (closer than ``MERGE_MM`` in x, z)."""
    return math.hypot(a.x_mm - b.x_mm, a.z_mm - b.z_mm) < MERGE_MM


def _fla(p: PalletPose) -> tuple[float, float, float]:
    """(forward, left, up) of a level-frame pose (y points down)."""
    return p.z_mm, -p.x_mm, -p.y_mm


def stacked(poses: Sequence[PalletPose], pallet: PalletType,
            supports: Sequence[PalletPose] = ()) -> list[bool]:
    """Whether each level-frame pose stands on another of ``poses`` or ``supports`` (the upper pallets of a
    stack), so is never the target."""
    return target_rule.on_another([_fla(p) for p in poses], pallet.face_width_mm, pallet.height_mm,
                                  [_fla(p) for p in supports])


def choose(poses: Sequence[PalletPose], rule: TargetSettings, pallet: PalletType | None = None,
           supports: Sequence[PalletPose] = ()) -> int | None:
    """Index of the target among accepted level-frame poses under the rule (None: no target); with ``pallet``,
    a pose standing on another (of ``poses`` or ``supports``) is never chosen."""
    idx = list(range(len(poses)))
    if pallet is not None:
        idx = [k for k, up in zip(idx, stacked(poses, pallet, supports), strict=True) if not up]
    k = target_rule.choose([(poses[i].z_mm, -poses[i].x_mm) for i in idx], rule)
    return None if k is None else idx[k]


def partly_found(reason: str | None) -> bool:
    """Whether a candidate rejected for ``reason`` is a partly found pallet (``PARTLY_FOUND``)."""
    return reason in PARTLY_FOUND


def unclear(target: PalletPose, partly: Sequence[PalletPose], rule: TargetSettings, pallet: PalletType,
            accepted: Sequence[PalletPose] = (), margin_mm: float = MERGE_MM) -> bool:
    """Whether the chosen ``target`` must not be reported: one of the ``partly`` found pallets (their rough poses)
    is the one it stands on, or — itself standing on none of ``partly`` and ``accepted`` — is preferred by the
    rule by more than ``margin_mm`` (``MERGE_MM``: another pallet; a tracked target keeps its place within the
    tracker's switch margin). ``index`` counts pallets, not distances: only the stack part applies."""
    if not partly:
        return False
    if stacked([target], pallet, partly)[0]:
        return True
    return _rival(target, partly, rule, pallet, [*accepted, target], margin_mm)


def _rival(target: PalletPose, others: Sequence[PalletPose], rule: TargetSettings, pallet: PalletType,
           supports: Sequence[PalletPose], margin_mm: float) -> bool:
    """Whether one of ``others`` — not in the target's column (another height of it: a ghost of its own face), not
    standing on another of them or on ``supports`` — is preferred by the rule by more than ``margin_mm`` (a
    negative margin: or within it, a tie). ``index`` counts pallets, not distances: never."""
    rest = [p for p in others if not same_column(p, target)]
    free = [p for p, up in zip(rest, stacked(rest, pallet, supports), strict=True) if not up]
    keys = target_rule.preference([(p.z_mm, -p.x_mm) for p in (target, *free)], rule)
    return keys is not None and any(k < keys[0] - margin_mm for k in keys[1:])


def tied(target: PalletPose, others: Sequence[PalletPose], rule: TargetSettings, pallet: PalletType,
         tie_mm: float) -> bool:
    """Whether another accepted pallet (of ``others``, not standing on one of them or on the target, not the
    target's own pallet) is preferred by the rule within ``tie_mm`` of ``target``: a vehicle between two
    pallets has no pallet straight ahead, and which of the two the rule picks is decided by the poses' errors
    (a few mm each), not by where they stand. ``index`` counts pallets: never a tie."""
    return tie_mm > 0.0 and _rival(target, others, rule, pallet, [target], -tie_mm)


#: the face probe beside a neighbour (:func:`face_beside`): gaps between the faces tried (mm), how far the probed
#: face may stand nearer or farther than the neighbour's plane (mm), how far from its own plane a point may lie
#: (mm), and the fraction of the face rectangle's measured points on that plane that makes it a face (a whole
#: EPAL face, pockets open, holds ~0.7), of at least PROBE_SEEN_FRACTION of its points (a black plastic face
#: under a D4xx has depth on ~40 % of it: fill loss, drivers/simulator/d4xx.py)
PROBE_GAPS_MM = tuple(range(30, 531, 50))
PROBE_DEPTH_MM = 150.0
PROBE_INLIER_MM = 30.0
PROBE_FACE_FRACTION = 0.5
PROBE_SEEN_FRACTION = 0.25
#: a probed face centred nearer a known pallet than this share of the face width overlaps that pallet's face
PROBE_OVERLAP = 0.9


def _face_points(pallet: PalletType) -> np.ndarray:
    """Points on a pallet's front face rectangle (pallet frame, its upper 3/4: the rows nearest the floor would
    meet the floor behind them), 25 mm apart across, five rows."""
    half, ref = pallet.face_width_mm / 2.0, pallet.reference_height_mm
    xs = np.arange(-half + 12.5, half, 25.0)
    ys = np.linspace(ref - pallet.height_mm + 10.0, ref - 0.25 * pallet.height_mm, 5)
    gx, gy = np.meshgrid(xs, ys)
    return np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])


def face_beside(view: LevelView, pose: PalletPose, pallet: PalletType, rule: TargetSettings,
                known: Sequence[PalletPose] = (), margin_mm: float = MERGE_MM) -> PalletPose | None:
    """A pallet face beside the chosen pallet that no candidate holds (its pockets not found), or None.

    Where the rule would prefer a pallet by more than ``margin_mm`` (as :func:`unclear`): the face rectangle
    placed beside ``pose`` in its own direction, ``PROBE_GAPS_MM`` apart, wholly in the image and where none
    of ``known`` is; the depth under its points read back into the level frame; their offsets along the face
    normal within ``PROBE_DEPTH_MM``, the median one the probed face's plane; a face when ``PROBE_FACE_FRACTION`` of the
    rectangle's measured points (and at least of ``PROBE_SEEN_FRACTION`` of all) lie within ``PROBE_INLIER_MM`` of
    that plane. ``view`` is the camera's depth, holes unfilled: a dark face's holes filled from behind it would
    read as a pocket's depth. ``index`` (no distances): never."""
    rot = pose.rotation()
    across, normal = rot[:, 0], rot[:, 2]
    base = _face_points(pallet) @ rot.T
    shifts = np.array([side * (pallet.face_width_mm + gap) for side in (-1.0, 1.0) for gap in PROBE_GAPS_MM])
    centres = pose.translation() + shifts[:, None] * across                    # (probes, 3)
    keys = target_rule.preference([(pose.z_mm, -pose.x_mm), *((c[2], -c[0]) for c in centres)], rule)
    if keys is None:
        return None
    # where a known pallet's face overlaps the probed one, no other pallet can stand
    want = [k for k, c in enumerate(centres) if keys[k + 1] < keys[0] - margin_mm
            and not any(math.hypot(c[0] - o.x_mm, c[2] - o.z_mm) < PROBE_OVERLAP * pallet.face_width_mm
                        and abs(c[1] - o.y_mm) < pallet.height_mm for o in known)]
    if not want:
        return None
    off, valid, in_image = _offsets(view, base[None, :, :] + centres[want][:, None, :], centres[want], normal)
    inside = np.all(in_image, axis=1)                                            # the whole face in the image
    near = valid & (np.abs(off) <= PROBE_DEPTH_MM + PROBE_INLIER_MM)
    # of the points the camera measured: a dark face has depth on a part of it only, all of that on its plane
    need = PROBE_FACE_FRACTION * np.maximum(valid.sum(axis=1), PROBE_SEEN_FRACTION * base.shape[0])
    for j in np.flatnonzero(inside & (near.sum(axis=1) >= need)):
        plane = float(np.median(off[j][near[j]]))
        if np.count_nonzero(near[j] & (np.abs(off[j] - plane) <= PROBE_INLIER_MM)) >= need[j]:
            t = centres[want[j]] + plane * normal
            return PalletPose(float(t[0]), float(t[1]), float(t[2]), pose.yaw_deg)
    return None


def _offsets(view: LevelView, pts: np.ndarray, centres: np.ndarray,
             normal: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(offset along ``normal`` from each probe's centre, has depth, in the image) of what the camera sees on the
    rays through level-frame points ``pts`` (probes, points, 3) of probes centred at ``centres`` (probes, 3)."""
    intr = view.intrinsics
    cam = pts.reshape(-1, 3) @ view.level_from_camera                            # level → camera (row vectors)
    in_front = cam[:, 2] > 1.0
    u, v = project_uv(intr, np.column_stack([cam[:, :2], np.maximum(cam[:, 2], 1.0)]))
    in_image = in_front & (u >= 0) & (u <= intr.width - 1) & (v >= 0) & (v <= intr.height - 1)
    ui = np.clip(np.round(u), 0, intr.width - 1).astype(np.int64)
    vi = np.clip(np.round(v), 0, intr.height - 1).astype(np.int64)
    d = view.depth[vi, ui].astype(np.float64)
    seen = level_points(view, np.column_stack([ui, vi]), d).reshape(pts.shape)
    shape = pts.shape[:-1]
    return ((seen - centres[:, None, :]) @ normal, ((d > 0) & in_image).reshape(shape), in_image.reshape(shape))


#: the probe under a chosen pallet (:func:`pallet_under`): the share of its pocket band's points that must be in
#: the image, of the block points there that must lie on one plane (within ``PROBE_INLIER_MM``), and of the pocket
#: points that must be open (no depth, or ``UNDER_OPEN_MM`` behind that plane) for a pallet face to stand there
UNDER_SEEN_FRACTION = 0.5
UNDER_BLOCK_FRACTION = 0.5
UNDER_OPEN_FRACTION = 0.6
UNDER_OPEN_MM = 60.0


def _pocket_band(pallet: PalletType) -> tuple[np.ndarray, np.ndarray]:
    """Points across a pallet's face in its pockets' band (pallet frame, 25 mm apart, three rows in the upper 60 %
    of the pockets' height: seen from above, the lower rows meet the bottom board's top a few cm behind the face)
    and whether each lies on a block (the face's front rectangles) rather than in a pocket."""
    half = pallet.face_width_mm / 2.0
    xs = np.arange(-half + 12.5, half, 25.0)
    top = pallet.y_of_height(pallet.pocket_bottom_mm + pallet.pocket_height_mm)
    ys = top + pallet.pocket_height_mm * np.array([0.2, 0.4, 0.6])
    gx, gy = np.meshgrid(xs, ys)
    rects = face_plane.face_rects(pallet)
    solid = np.zeros(gx.size, bool)
    for a, b, c, d in rects:
        solid |= (gx.ravel() >= a) & (gx.ravel() <= b) & (gy.ravel() >= c) & (gy.ravel() <= d)
    return np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)]), solid


def pallet_under(view: LevelView, pose: PalletPose, pallet: PalletType) -> bool:
    """Whether a pallet face stands right under ``pose`` (one pallet height lower, the same face plane within
    ``PROBE_DEPTH_MM``) that no candidate holds: the pallet a stack's upper one stands on, its pockets not found.

    The stack rule (:func:`stacked`) never chooses the upper pallet, but it knows only the pallets found; a
    stack's bottom pallet whose pockets no slice held (bitten by the floor's invalid pixels at 3 m) left the upper
    one to be reported. Its face is told from a rack beam or a load under the pallet by its pattern: in the
    pocket band, the blocks' points on one plane and the pockets' open behind it (a beam is solid across)."""
    band, solid = _pocket_band(pallet)
    if not solid.any() or solid.all():
        return False
    rot = pose.rotation()
    normal = rot[:, 2]
    centre = pose.translation() + pallet.height_mm * rot[:, 1]                   # one pallet height lower
    off, valid, in_image = _offsets(view, (band @ rot.T + centre)[None], centre[None], normal)
    off, valid, in_image = off[0], valid[0], in_image[0]
    if np.count_nonzero(in_image) < UNDER_SEEN_FRACTION * band.shape[0]:
        return False
    blocks = valid & solid & (np.abs(off) <= PROBE_DEPTH_MM + PROBE_INLIER_MM)
    if np.count_nonzero(blocks) < UNDER_BLOCK_FRACTION * np.count_nonzero(solid & in_image):
        return False
    plane = float(np.median(off[blocks]))
    on = np.count_nonzero(blocks & (np.abs(off - plane) <= PROBE_INLIER_MM))
    opened = np.count_nonzero(~solid & in_image & (~valid | (off > plane + UNDER_OPEN_MM)))
    return bool(on >= UNDER_BLOCK_FRACTION * np.count_nonzero(solid & in_image)
                and opened >= UNDER_OPEN_FRACTION * np.count_nonzero(~solid & in_image))
