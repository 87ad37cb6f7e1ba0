"""Step 6: rough pose from the pocket corners A–D and the centre E (thesis §3.3.5).

The thesis takes the face normal from three of the four outer pocket corners
and E, the centre of the rectangle A–D, as the translation, applying only the
rotation about gravity. Here the normal comes from a least-squares line
through all eight pocket corners in the level frame's ground plane (x, z): the
same assumption (pitch and roll zero) with the noise of one corner averaged
out, and no corner choice to make. E is the mean of the eight corners: the
face centre at mid-pocket height, which is the pallet types' reference point.
"""

from __future__ import annotations

import math

import numpy as np

from appliance.estimator.pockets import PocketPair
from appliance.geometry import PalletPose


def rough_pose(pair: PocketPair) -> PalletPose:
    """Level-frame 4-DoF pose of the reference point from a pocket pair."""
    pts = np.vstack([pair.left.corners, pair.right.corners])
    e = pts.mean(axis=0)
    xz = pts[:, [0, 2]] - e[[0, 2]]
    # Principal direction of the corners in the ground plane = the face's x axis.
    _, _, vt = np.linalg.svd(xz, full_matrices=False)
    ax, az = vt[0]
    if ax < 0:
        ax, az = -ax, -az
    yaw = math.degrees(math.atan2(-az, ax))
    return PalletPose(float(e[0]), float(e[1]), float(e[2]), yaw)
