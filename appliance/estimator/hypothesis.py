"""Where a pallet may be, and how much registration effort it gets: :class:`Hypothesis` and :class:`Budget`.

A search frame's pocket pairs and a tracking frame's predicted poses are the same kind of thing after detection:
a start pose and an image box to crop, registered and judged by one path. Only two things differ, and both are
said here: a pose from pockets is ~30 mm and a few degrees off (the face plane is fitted before ICP), a predicted
one a few mm (ICP starts from it); and the candidate registered from a predicted pose has had no pockets seen
(the quality gate then checks them: :mod:`~appliance.estimator.pocket_check`).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import TYPE_CHECKING

from appliance.estimator.face_plane import MAX_FACE_POINTS
from appliance.estimator.pockets import PocketPair
from appliance.geometry import PalletPose

if TYPE_CHECKING:
    from appliance.estimator.model import PalletModel

#: an image box: u0, v0, u1, v1 (pixels, ends exclusive)
Box = tuple[int, int, int, int]

#: ICP iterations of a candidate that is not the likely target: kiss-icp converges linearly here, and after 10
#: of 30 iterations a pose is within ~10 mm of the end, enough to track and judge a neighbour
NEIGHBOUR_ICP_ITERATIONS = 10
#: ICP iterations of a tracking frame's target, which starts a few mm off at the tracker's prediction
TRACKING_ICP_ITERATIONS = 10
#: face-plane support of a neighbour's fits (every second pixel where the target keeps every one)
NEIGHBOUR_FACE_POINTS = 4000


@dataclass(frozen=True)
class Hypothesis:
    """A pallet to register: the pockets that found it (None: a tracked pallet's predicted pose), its start pose
    (level frame) and the image box its cloud is cropped from."""

    pair: PocketPair | None
    rough: PalletPose
    roi: Box
    #: the pallet type it is registered as (None: the estimator's default type)
    model: PalletModel | None = None

    @property
    def from_pockets(self) -> bool:
        return self.pair is not None


class Budget(enum.Enum):
    """The registration effort a candidate gets: the likely target of a search frame ``FULL``, of a tracking
    frame ``TRACKING`` (it starts at the prediction), every other candidate ``NEIGHBOUR``."""

    FULL = "full"
    TRACKING = "tracking"
    NEIGHBOUR = "neighbour"

    def icp_iterations(self, configured: int) -> int:
        """kiss-icp iterations within the configured ``icp_max_iterations``."""
        if self is Budget.FULL:
            return configured
        return min(configured, TRACKING_ICP_ITERATIONS if self is Budget.TRACKING else NEIGHBOUR_ICP_ITERATIONS)

    @property
    def face_points(self) -> int:
        """The cap on the face-plane fit's cloud."""
        return NEIGHBOUR_FACE_POINTS if self is Budget.NEIGHBOUR else MAX_FACE_POINTS
