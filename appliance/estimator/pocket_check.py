"""Step 10b: the pockets are where the pose says — the check of a pose no pocket search produced.

A candidate found by the pocket search (steps 3–5) has its pockets by
construction. A tracking frame registers the tracked pallets from their
predicted poses instead (no slices searched), and there Q = 10·r/ε alone is
not enough: the face's long boards and the deck look the same anywhere along
the face, and a pose 100–400 mm beside a pallet was measured with Q 0.8–1.6
(τ = 0.5). So the pose must also predict the frame's depth where it matters:

- on the face's front rectangles (blocks, boards) the depth lies on the face
  plane, within ``band``;
- inside the fork pockets the depth lies behind the plane (floor, the far
  side, the hall) or is missing.

Each side is sampled on a grid inset from its edges, projected into the image
and read from the full-resolution depth; points outside the image count for
neither. Shifted by a block's width the face fails on the blocks, shifted by
a pocket's it fails on the pockets.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from appliance.estimator.face_plane import face_rects
from appliance.estimator.level import LevelView
from appliance.geometry import PalletPose, project_uv
from appliance.pallet_types import PalletType

if TYPE_CHECKING:
    from appliance.estimator.model import PalletModel

#: sample spacing and inset from the rectangles' edges (mm): mixed pixels and the shadow band stay out
SAMPLE_MM = 10.0
INSET_MM = 15.0
#: the face is judged in columns this wide (mm): every part of it must be there, not most of it
COLUMN_MM = 50.0
#: at least this fraction of each face column's samples must be on the plane, of each pocket's behind it
MIN_EACH = 0.35
#: the on-plane band: this many σ of the face fit's residual, and never less than MIN_BAND_MM
BAND_SIGMAS = 3.0
MIN_BAND_MM = 20.0
#: a column or pocket with fewer samples than this says nothing
MIN_SAMPLES = 5


def _grid(rects: list[tuple[float, float, float, float]]) -> np.ndarray:
    """Points (N, 3) on the front plane z = 0 every SAMPLE_MM inside the rectangles (x0, x1, y0, y1), inset by
    INSET_MM — a board thinner than twice that keeps its middle row."""
    out = []
    for x0, x1, y0, y1 in rects:
        inset_y = min(INSET_MM, (y1 - y0) / 2.0)
        xs = np.arange(x0 + INSET_MM, x1 - INSET_MM + 1e-6, SAMPLE_MM)
        ys = np.arange(y0 + inset_y, y1 - inset_y + 1e-6, SAMPLE_MM)
        if len(xs) and len(ys):
            gx, gy = np.meshgrid(xs, ys)
            out.append(np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)]))
    return np.vstack(out) if out else np.zeros((0, 3))


def samples(pallet: PalletType) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(face points, their column, pocket points, their pocket): pallet-frame samples of the face's front
    rectangles, grouped in COLUMN_MM columns across the face, and of each pocket."""
    face = _grid([tuple(r) for r in face_rects(pallet)])
    columns = np.floor((face[:, 0] - face[:, 0].min()) / COLUMN_MM).astype(np.int64)
    lo = pallet.y_of_height(pallet.pocket_bottom_mm + pallet.pocket_height_mm)
    hi = pallet.y_of_height(pallet.pocket_bottom_mm)
    half = pallet.pocket_width_mm / 2.0
    parts = [_grid([(cx - half, cx + half, min(lo, hi), max(lo, hi))]) for cx in pallet.pocket_centres_x_mm]
    pockets = np.vstack(parts)
    which = np.concatenate([np.full(len(p), k) for k, p in enumerate(parts)])
    return face, columns, pockets, which


def _read(view: LevelView, pose: PalletPose, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(measured depth, the depth the pose predicts, in view) at the sample points; depth 0 out of view."""
    cam = (pts @ pose.rotation().T + pose.translation()) @ view.level_from_camera
    seen = cam[:, 2] > 1.0
    intr = view.intrinsics
    u_px, v_px = project_uv(intr, np.where(seen[:, None], cam, 1.0))
    u, v = np.round(u_px).astype(np.int64), np.round(v_px).astype(np.int64)
    seen &= (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    d = np.zeros(len(pts))
    d[seen] = view.depth.reshape(-1)[(v * intr.width + u)[seen]]          # read by flat index
    return d, cam[:, 2], seen


def _per_group(hit: np.ndarray, seen: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Fraction of ``hit`` among the seen samples of each group; NaN for a group with fewer than MIN_SAMPLES
    seen (or with any sample out of view)."""
    n = np.bincount(group, minlength=group.max() + 1)
    n_seen = np.bincount(group, weights=seen, minlength=len(n))
    n_hit = np.bincount(group, weights=hit & seen, minlength=len(n))
    frac = np.full(len(n), np.nan)
    ok = (n_seen == n) & (n_seen >= MIN_SAMPLES)
    frac[ok] = n_hit[ok] / n_seen[ok]
    return frac


def _per_measured(hit: np.ndarray, seen: np.ndarray, measured: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Fraction of ``hit`` among the *measured* samples of each group (NaN where any sample is out of view, as
    :func:`_per_group`); a group with fewer than MIN_SAMPLES measured says nothing and reads 1.0 (no veto)."""
    n = np.bincount(group, minlength=group.max() + 1)
    n_seen = np.bincount(group, weights=seen, minlength=len(n))
    n_measured = np.bincount(group, weights=measured, minlength=len(n))
    n_hit = np.bincount(group, weights=hit & measured, minlength=len(n))
    frac = np.full(len(n), np.nan)
    in_view = n_seen == n
    frac[in_view] = 1.0
    ok = in_view & (n_measured >= MIN_SAMPLES)
    frac[ok] = n_hit[ok] / n_measured[ok]
    return frac


def fractions(view: LevelView, pose: PalletPose, model: PalletModel,
              sigma_mm: float, measured_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Per column of the face the fraction of its samples on the face plane, per pocket the fraction behind it
    or unmeasured (NaN where not wholly in view). ``measured_only``: a face sample without depth counts for
    neither (no data is no evidence of a missing part), so a column is judged on the samples that have depth."""
    band = max(MIN_BAND_MM, BAND_SIGMAS * sigma_mm) if math.isfinite(sigma_mm) else 2.0 * MIN_BAND_MM
    face, columns, pockets, which = model.pocket_samples
    d, z, seen = _read(view, pose, face)
    hit = (d > 0) & (np.abs(d - z) < band)
    on = _per_measured(hit, seen, seen & (d > 0), columns) if measured_only else _per_group(hit, seen, columns)
    d, z, seen = _read(view, pose, pockets)
    through = _per_group((d <= 0) | (d > z + band), seen, which)
    return on, through


def check(view: LevelView, pose: PalletPose, model: PalletModel, sigma_mm: float,
          measured_only: bool = False) -> str | None:
    """Why the frame's depth does not show the pallet's face and pockets at ``pose`` (a reason code), or None.

    Every column of the face and every pocket must be seen on its own (``MIN_EACH``), not the face on
    average: the face is periodic — shifted by one block pitch, two of three blocks and one of two pockets
    still match, and only the block that moved off the pallet tells; between two pallets standing side by side
    the gap is a pocket's width, and only the boards missing above it tell. A pallet not wholly in view is not
    confirmed (the full search takes over)."""
    on, through = fractions(view, pose, model, sigma_mm, measured_only)
    if np.isnan(on).any() or np.isnan(through).any():
        return "pockets_unseen"
    if on.min() < MIN_EACH or through.min() < MIN_EACH:
        return "pockets_missing"
    return None
