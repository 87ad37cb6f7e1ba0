"""What the estimator says about one frame: :class:`Measurement` and its :class:`Candidate` pallets.

Poses are kept in the level frame (where the method works) and reported in the
camera optical frame (what ``palletd replay`` prints and ground truth uses).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from appliance.estimator.hypothesis import Budget
from appliance.estimator.pockets import PocketPair
from appliance.estimator.quality import Quality
from appliance.estimator.types import TypeFit, close_fit
from appliance.geometry import CameraPose, Mount, PalletPose, level_to_camera_pose

if TYPE_CHECKING:
    from appliance.estimator.model import PalletModel


@dataclass(frozen=True)
class Candidate:
    """One pallet the pocket search found, refined and judged; ``reason`` None means accepted."""

    #: the pockets that found it (None: registered from a tracked pallet's predicted pose, no pocket search)
    pair: PocketPair | None
    rough: PalletPose
    pose: PalletPose
    quality: Quality
    reason: str | None
    roi: tuple[int, int, int, int]
    #: the face-plane fit's support (points) and residual σ (mm), which the target's finishing steps weigh by
    face_points: int = 0
    face_sigma_mm: float = math.inf
    #: the pose of the face-plane fit after ICP, before the floor prior (where the finishing steps start)
    face_pose: PalletPose | None = None
    #: the registration effort it had (a ``NEIGHBOUR`` chosen as the target is registered again in full before
    #: it is finished)
    budget: Budget = Budget.FULL
    #: the quality gate has run (``reason`` and ``quality`` are its verdict); until then it counts as accepted
    judged: bool = False
    #: the pallet type it was registered and judged as (None: the estimator's default type)
    model: PalletModel | None = None
    #: the σ (°) of the finished target's yaw, from the yaw sensors the side-face fusion kept
    #: (:func:`~appliance.estimator.side_face.combine`); nan where it did not run (neighbours, tracking seeds
    #: without a face σ): the tracker then weighs the yaw by its distance model
    yaw_sigma_deg: float = math.nan

    @property
    def accepted(self) -> bool:
        return self.reason is None

    @property
    def pallet_type(self) -> str | None:
        return None if self.model is None else self.model.pallet.name


@dataclass(frozen=True)
class Measurement:
    """The estimator's result for one frame.

    ``found``: a pocket pair was found; ``accepted``: the target passed the
    quality gate. ``pallet`` is the target's pose in the camera frame (the best
    rejected candidate's when none was accepted; None when nothing was found).
    ``pallets_seen`` counts distinct accepted pallets, ``candidates`` holds all
    refined candidates (accepted first). ``reason`` is "ok" or a short code
    saying why not found / not accepted. ``budget_exhausted``: the frame's
    time budget cut an optional search short (``cut_short`` says which).
    """

    frame_number: int
    timestamp_ms: float
    found: bool
    accepted: bool
    reason: str
    latency_ms: float
    mount: Mount | None = None
    target: Candidate | None = None
    candidates: tuple[Candidate, ...] = ()
    timings_ms: dict[str, float] = field(default_factory=dict)
    #: the optional steps the frame time budget cut short (``[estimator] frame_budget_ms``; e.g. "front view"),
    #: so a ``no_pockets`` after a cut search is told from one after a complete search
    cut_short: tuple[str, ...] = ()
    #: the target's place as each configured type fits it (accepted candidates only), best first: the first is
    #: the type reported (:mod:`~appliance.estimator.types`)
    type_fits: tuple[TypeFit, ...] = ()
    #: the first of ``type_fits`` was told from the second by the pallet's length, where their faces fit alike
    #: (:mod:`~appliance.estimator.pallet_shape`)
    type_by_shape: bool = False

    @property
    def pallet_type(self) -> str | None:
        """The target's pallet type (the type that fits it best), None without a target."""
        return None if self.target is None else self.target.pallet_type

    @property
    def type_unclear(self) -> bool:
        """Whether the two best types fit the target within ``types.TYPE_MARGIN`` of each other and its length
        did not tell them apart."""
        return close_fit(self.type_fits) and not self.type_by_shape

    @property
    def yaw_sigma_deg(self) -> float | None:
        """The target's yaw σ (°) from the side-face fusion (:attr:`Candidate.yaw_sigma_deg`), 3 decimals; None
        without a target or where it was not fused."""
        if self.target is None or not math.isfinite(self.target.yaw_sigma_deg):
            return None
        return round(self.target.yaw_sigma_deg, 3)

    @property
    def pallet(self) -> CameraPose | None:
        if self.target is None or self.mount is None:
            return None
        return level_to_camera_pose(self.target.pose, self.mount)

    @property
    def quality(self) -> Quality | None:
        return None if self.target is None else self.target.quality

    @property
    def budget_exhausted(self) -> bool:
        return bool(self.cut_short)

    @property
    def pallets_seen(self) -> int:
        return sum(1 for c in self.candidates if c.accepted)

    def to_dict(self) -> dict[str, Any]:
        """The JSON object of one ``palletd replay`` line."""
        pallet = self.pallet
        acc = [c for c in self.candidates if c.accepted]
        return {
            "frame": self.frame_number,
            "timestamp_ms": self.timestamp_ms,
            "found": self.found,
            "accepted": self.accepted,
            "pallet": None if pallet is None else {k: round(v, 2) for k, v in pallet.to_dict().items()},
            "quality": None if self.quality is None else self.quality.to_dict(),
            "pallets_seen": self.pallets_seen,
            "candidates": [{k: round(v, 2) for k, v in level_to_camera_pose(c.pose, self.mount).to_dict().items()}
                           for c in acc] if self.mount is not None else [],
            "reason": self.reason,
            "pallet_type": self.pallet_type,
            "type_unclear": self.type_unclear,
            "type_by_shape": self.type_by_shape,
            "yaw_sigma_deg": self.yaw_sigma_deg,
            "budget_exhausted": self.budget_exhausted,
            "latency_ms": round(self.latency_ms, 3),
        }
