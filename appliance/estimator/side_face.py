"""Step 9f: the target's final yaw — the face plane's, combined with the other yaw sensors that see the pallet.

The face-plane fit's yaw is limited by the D415's spatially correlated depth
noise: at 3 m the ~800 mm face holds only some fifteen independent noise cells
and its yaw scatters by about 0.7° (0.5° even for a fit of every true face
pixel). Where they are seen, the walls along the pallet's depth axis (the side
face and the pockets' side walls, :mod:`~appliance.estimator.walls`) and the
top deck's long edges (:mod:`~appliance.estimator.deck_edges`) and the
pockets' top edges (:mod:`~appliance.estimator.pocket_tops`: where a load
hides the deck, the camera still looks down onto the pockets) measure the
same yaw with other noise; the estimates are combined by their variances, each
σ counting independent noise cells, not points, and only those that agree with
the rest are used.

(The module keeps its name from when the side face was the one other sensor.)
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from appliance.estimator import deck_edges, face_plane, pocket_tops, walls
from appliance.estimator.level import LevelView
from appliance.geometry import PalletPose

if TYPE_CHECKING:
    from appliance.estimator.model import PalletModel

#: a sensor must agree with the others within this many combined σ. Only a gross disagreement drops one: the
#: sensors' σ come out ~1.4× too small under ``d415-real`` (the median |error| / σ of the combined yaw is 0.94,
#: a normal's 0.67), and at 3 σ, with a 3° cap on any correction, the consensus dropped the walls and deck edges
#: that were right where the face was 3-4° off (docs/tuning.md "Yaw sensors: only gross disagreement drops one")
AGREE_SIGMAS = 5.0
#: of two sensors that disagree, the second replaces the first (the face) only when its σ is this many times smaller
OVERRIDE_RATIO = 4.0
#: the walls are measured only when the face plane's yaw σ exceeds this (°)
WALLS_FROM_DEG = 0.1
#: the share of the D415's depth-noise variance that is spatially correlated (the rest is per pixel)
CORRELATED_FRACTION = 0.7
#: the size (px at 848 px width) of the cells within which that correlated share is one value, for the face's
#: yaw: a real D4xx's depth noise is smooth over a patch, ~24-36 px (drivers/simulator/d4xx.py LF_CELL_PX, its
#: Gaussian-blurred grid), not the 10 px of walls.CELL_PX. With 10 px cells the face's σ said 0.2-0.5° where
#: its yaw was 1-3° off under ``d415-real`` (errors 3.5 σ RMS, docs/tuning.md "Yaw and height under the D4xx
#: model"): the tilt a smooth field puts across the ~160 px of a face at 3 m is no noise the residuals show.
FACE_NOISE_CELL_PX = 36.0
#: the face residuals' share that survives 16 px averaging (face_plane.smooth_noise_share) on the D415 model
#: (median 0.22, 6 px ripples) and on the D4xx model (median 0.55, smooth over ~36 px), seeds 500/501 floor,
#: loaded, approach, rack, beam, still: between them the noise cells grow from walls.CELL_PX to
#: FACE_NOISE_CELL_PX (walls: to walls.NOISE_CELL_PX; pocket tops: their edge jitter from 0 to all of it)
SHARE_SHORT, SHARE_SMOOTH = 0.22, 0.55


def smoothness(share: float) -> float:
    """0 (noise correlated over a few pixels) … 1 (smooth over tens) from :func:`face_plane.smooth_noise_share`;
    1 where it could not be measured (the cautious σ)."""
    if not math.isfinite(share):
        return 1.0
    return min(1.0, max(0.0, (share - SHARE_SHORT) / (SHARE_SMOOTH - SHARE_SHORT)))


def face_yaw_sigma_deg(n: int, sigma_mm: float, model: PalletModel, stride_px: int = 1,
                       width_px: int = 848, smooth: float = 1.0) -> float:
    """σ of the face plane's yaw from its residual σ and points (spread: uniform over the face width).

    The points are ``stride_px`` apart (the face cloud thins near faces); the D415's noise is shared within
    cells of :data:`~appliance.estimator.walls.CELL_PX`, so the independent samples are the cells the points
    cover, not the points (at 3 m the ~1300 face points are some 15 cells: σ ≈ 0.7°, where counting every
    20 points as one said 0.45°). The cells are walls.CELL_PX wide for noise that is correlated over a few pixels
    (``smooth`` 0), FACE_NOISE_CELL_PX for a D4xx's smooth noise (``smooth`` 1, see :func:`smoothness`)."""
    if n <= 0 or not math.isfinite(sigma_mm):
        return math.inf
    cell = (walls.CELL_PX + smooth * (FACE_NOISE_CELL_PX - walls.CELL_PX)) * width_px / 848.0
    cells = max(n * min(1.0, (stride_px / cell) ** 2), 1.0)
    spread = model.pallet.face_width_mm / math.sqrt(12.0)
    # The correlated share averages over the cells, the per-pixel share over the points.
    var = sigma_mm**2 * (CORRELATED_FRACTION / cells + (1.0 - CORRELATED_FRACTION) / n)
    return math.degrees(math.sqrt(var) / spread)


def combine(view: LevelView, pose: PalletPose, model: PalletModel, face_n: int,
            face_sigma_mm: float) -> tuple[PalletPose, float]:
    """The pose with its yaw the variance-weighted mean of the face's and of the other yaw sensors that see the
    pallet (the walls along its depth axis, the top deck's long edges, the pockets' top edges), turned about the
    reference point; and that mean's σ (°) from the sensors it kept (nan where the face gave no σ and the pose is
    returned as it was). The tracker weighs the frame's yaw by it: one pose's yaw is 0.14° sure where walls agree
    with the face and 2° where the face alone sees it at 3 m.

    The sensors are checked against each other, not against the face alone: at 3 m the face plane is the
    noisiest of them (σ ≈ 0.7°), and a gate around it threw the better sensors away exactly where the face was
    worst. While three or more are left, the one furthest from the mean of the others, beyond AGREE_SIGMAS of
    their combined σ, is dropped; of two that disagree the face is kept unless the other is far more precise.
    No correction is capped: a 3° cap kept faces 3-4° off against walls and deck edges that agreed on the truth.
    """
    box = face_plane.face_box(view, pose, model)
    if box is None or face_n <= 0 or not math.isfinite(face_sigma_mm):
        return pose, math.nan
    # How smooth the depth noise is, from the face's own residuals: it sets how many independent cells the face
    # and the walls hold, and whether the pocket tops' edges jitter (a D4xx stereo matcher's both).
    smooth = smoothness(face_plane.smooth_noise_share(model, pose, face_plane.face_cloud(view, pose, model),
                                                      pose.z_mm / view.intrinsics.fx, face_sigma_mm,
                                                      view.intrinsics.width))
    s_face = face_yaw_sigma_deg(face_n, face_sigma_mm, model, box[4], view.intrinsics.width, smooth)
    if not math.isfinite(s_face):
        return pose, math.nan
    # The walls cost ~1.4 ms; where the face alone is this precise (nearer than ~1.7 m) they add little.
    wall = walls.wall_yaw(view, pose, model, smooth) if s_face > WALLS_FROM_DEG else None
    sensors = [(0.0, s_face)] + [e for e in (None if wall is None else wall[:2],
                                             deck_edges.deck_yaw(view, pose, model),
                                             pocket_tops.pocket_top_yaw(view, pose, model, smooth))
                                 if e is not None and e[1] > 0]
    shift, sigma = fused(sensors)
    return PalletPose(pose.x_mm, pose.y_mm, pose.z_mm, pose.yaw_deg + shift), sigma


def fused(sensors: list[tuple[float, float]]) -> tuple[float, float]:
    """The variance-weighted mean of (value, σ) estimates after dropping those that disagree with the rest (when
    only two are left and they disagree, the first, unless the other's σ is OVERRIDE_RATIO times smaller), and
    that mean's σ from the estimates it kept."""
    kept = _agreeing(sensors)
    w = sum(1.0 / s**2 for _, s in kept)
    return sum(d / s**2 for d, s in kept) / w, 1.0 / math.sqrt(w)


def _agreeing(sensors: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The (value, σ) estimates :func:`fused` averages: while three or more are left, the one furthest from
    the others' mean beyond AGREE_SIGMAS of their combined σ is dropped; of two that disagree, one is kept."""
    live = list(sensors)
    while len(live) >= 2:
        worst, worst_z = -1, AGREE_SIGMAS
        for i, (d, s) in enumerate(live):
            others = live[:i] + live[i + 1:]
            w = sum(1.0 / so**2 for _, so in others)
            mean = sum(do / so**2 for do, so in others) / w
            z = abs(d - mean) / math.sqrt(s**2 + 1.0 / w)
            if z > worst_z:
                worst, worst_z = i, z
        if worst < 0:
            break
        if len(live) == 2:
            # Two that disagree: the first (the face), unless the other is OVERRIDE_RATIO times more precise.
            # Keeping the face always kept one 3° off at 3.2 m (σ 1.9°, the D4xx's smooth noise) against walls
            # 0.5° off (σ 0.15°); the more precise of the two took walls 4.3° off (σ 0.30°) over a face 2.0° off
            # (σ 0.69°) on floor 501 frame 2.
            live = live[1:] if live[1][1] * OVERRIDE_RATIO < live[0][1] else live[:1]
            break
        del live[worst]
    return live
