"""The estimator's depth with its small holes filled: a dark or speckled face's invalid pixels take the depth
around them.

A D4xx sees too little texture on dark wood and black plastic: a quarter to two thirds of such a face has no
depth, in blobs a few pixels wide, and the depth slices then hold no face and no pocket rectangles (issue 16's
``dark`` scenario found 30 % of its targets). Each invalid pixel of a *small* hole — one that holds no
``HOLE_PX`` square: speckle, the few-pixel bands a stereo camera leaves at depth jumps — takes the farthest valid
depth within ``HOLE_PX`` of it, as librealsense's ``hole_filling_filter`` does in its default mode ("farest from
around"): inside a face that is the face's depth, at a face's edge the depth behind it, so a pocket does not close
and a face does not grow. Large holes stay unseen: filled, a region the camera does not see (under a rack beam,
beyond its range, a pocket with no depth inside) became a surface, and a rack approach accepted a pallet 160 mm
too low (docs/tuning.md, "Small holes filled for the estimator"). Two OpenCV morphology passes and a grey-level
dilation (the farthest depth in a window) do it in ~1 ms at 848 × 480.

Only the estimator sees the filled depth. The put-away stage's volume check must tell a box it cannot see from an
empty one (an unseen voxel is never free), and the frame the diagnostics keep and the recordings hold is the
camera's: a replay fills it again, the same way.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from drivers.base import Frame, frame_problem

#: a hole that holds no square this wide (px at 848 px width; odd) is small and filled: a dark face's speckle is a
#: few to ~15 px across, a pocket's opening at 3 m ~65 × 28 px
HOLE_PX = 15


#: no filling where the scaled square is narrower than this: on a coarse sensor (the real ToF recording, 176 px
#: wide: 3 px, 48 mm at 2.6 m) the farthest neighbour moves a face's edge by a whole pixel, more than the pocket
#: gates allow (its frame 43 lost its pockets), and its holes are single pixels the search copes with
MIN_KERNEL_PX = 5


def kernel_px(width: int) -> int:
    """``HOLE_PX`` at an image ``width`` px wide (odd, at least 3)."""
    k = max(3, round(HOLE_PX * width / 848.0))
    return k if k % 2 else k + 1


def fill_small_holes(frame: Frame) -> Frame:
    """``frame`` with its small holes filled (module docstring); a frame the estimator will refuse
    (:func:`frame_problem`), one from a coarse sensor (``MIN_KERNEL_PX``) or one without small holes unchanged."""
    if frame_problem(frame) is not None:
        return frame
    depth = frame.depth
    k = kernel_px(depth.shape[1])
    if k < MIN_KERNEL_PX:
        return frame
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (k, k))
    invalid = (depth == 0).view(np.uint8)
    # the holes that hold a whole kernel square (an opening of the invalid mask) are large: the rest is small
    large = cv2.dilate(cv2.erode(invalid, kernel, borderValue=0), kernel)
    small = invalid > large
    if not small.any():
        return frame
    farthest = cv2.dilate(depth, kernel)                       # the farthest valid depth in the window
    return dataclasses.replace(frame, depth=np.where(small, farthest, depth))
