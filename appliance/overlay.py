"""The picture ``palletd inspect`` writes: what the estimator saw in one frame.

The depth map coloured (near = red, far = blue, no data black), the pixels of
the slice the target's pockets came from tinted white, every hole rectangle of
every searched slice (thin grey), the chosen pocket pair (green, yellow when
not accepted), the other candidates (orange), the template projected at the
refined pose (cyan dots) and the numbers as text under the image: result,
reason, pose, quality, latency and, where the recording has it, the ground
truth and the error. People debug the estimator by looking at this; it is
library code so that a notebook or a test can draw a frame without the command line.
"""

from __future__ import annotations

import math
import textwrap

import cv2
import numpy as np

from appliance.estimator import Estimator, Measurement, quality, slicing
from appliance.estimator.level import level_frame, sanitize_depth
from appliance.geometry import project_points
from drivers.base import Frame

#: the picture is scaled up to at least this width (a ToF frame is 176 px wide)
MIN_WIDTH_PX = 848
FONT = cv2.FONT_HERSHEY_SIMPLEX


def colour_depth(depth_mm: np.ndarray, lo_mm: float, hi_mm: float) -> np.ndarray:
    """BGR picture of a depth map: turbo colours from lo (red) to hi (blue), black where there is no data."""
    valid = depth_mm > 0
    norm = np.clip((hi_mm - depth_mm) / max(hi_mm - lo_mm, 1.0), 0.0, 1.0)
    img = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[~valid] = 0
    return img


def render(frame: Frame, m: Measurement, est: Estimator, record: list, floor_known: bool) -> np.ndarray:
    """The overlay picture of one frame's measurement (``record``: the slices' holes the estimator collected;
    ``floor_known``: the mount was given, not found in the image, as the estimator levelled the frame)."""
    intr = frame.intrinsics
    depth = sanitize_depth(frame.depth, frame.depth_scale_m)
    s = est.settings
    img = colour_depth(depth, s.min_range_mm, s.max_range_mm)
    scale = max(1, math.ceil(MIN_WIDTH_PX / intr.width))
    target = m.target
    mount = m.mount
    view = level_frame(depth, intr, mount, floor_known=floor_known) if mount is not None else None
    # A tracking frame registers the tracked pallets from their predictions without a pocket search: its
    # candidates have no pocket pair (nor slice) to draw, only the ROI and the template (the live page shows them).
    if target is not None and target.pair is not None and view is not None:
        # The chosen slice, tinted.
        sl = slicing.slice_mask(view.z, target.pair.z0, s.slice_depth_mm)
        sl = cv2.resize(sl, (intr.width, intr.height), interpolation=cv2.INTER_NEAREST) > 0
        img[sl] = (0.55 * img[sl] + 0.45 * 255).astype(np.uint8)
    img = cv2.resize(img, (intr.width * scale, intr.height * scale), interpolation=cv2.INTER_NEAREST)
    step = view.step if view is not None else 1
    k = step * scale

    def poly(corners: np.ndarray, colour: tuple[int, int, int], thick: int) -> None:
        pts = np.round((np.asarray(corners) + 0.5) * k - 0.5).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(img, [pts], True, colour, thick, cv2.LINE_AA)

    for _, rects in record:
        for r in rects:
            poly(r.corners, (150, 150, 150), 1)
    for c in m.candidates:
        if c is not target and c.pair is not None:
            for p in (c.pair.left, c.pair.right):
                poly(p.rect.corners, (0, 140, 255), 2)
    if target is not None:
        colour = (0, 220, 0) if m.accepted else (0, 220, 255)
        for p in (target.pair.left, target.pair.right) if target.pair is not None else ():
            poly(p.rect.corners, colour, 2)
        u0, v0, u1, v1 = target.roi
        cv2.rectangle(img, (u0 * scale, v0 * scale), (u1 * scale - 1, v1 * scale - 1), (255, 255, 255), 1)
        pts = quality.visible_template(est.model_of(target).template, target.pose)   # its own type's template
        cam = pts @ view.level_from_camera
        cam = cam[cam[:, 2] > 1.0]
        uv = project_points(intr, cam)
        for u, v in np.round((uv + 0.5) * scale - 0.5).astype(int):
            if 0 <= u < img.shape[1] and 0 <= v < img.shape[0]:
                cv2.circle(img, (int(u), int(v)), max(1, scale // 2), (255, 255, 0), -1)
    per_line = max(40, img.shape[1] // 9)
    lines = [part for line in text_lines(frame, m) for part in textwrap.wrap(line, per_line, subsequent_indent="    ")]
    line_h = 22
    panel = np.full((line_h * len(lines) + 10, img.shape[1], 3), 255, np.uint8)
    for i, line in enumerate(lines):
        cv2.putText(panel, line, (8, 18 + i * line_h), FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([img, panel])


def text_lines(frame: Frame, m: Measurement) -> list[str]:
    """The numbers under the picture."""
    out = [f"frame {m.frame_number}  t {m.timestamp_ms:.0f} ms  found {m.found}  accepted {m.accepted}  "
           f"reason {m.reason}  pallets seen {m.pallets_seen}  latency {m.latency_ms:.1f} ms"]
    p = m.pallet
    if p is not None:
        out.append(f"pallet (camera frame): x {p.x_mm:.1f}  y {p.y_mm:.1f}  z {p.z_mm:.1f} mm  yaw {p.yaw_deg:.2f} deg")
    q = m.quality
    if q is not None and m.target is not None and m.target.pair is None:
        out.append(f"quality: fitness r {q.fitness:.3f}  rmse {q.rmse_mm:.2f} mm  Q {q.q:.3f}   tracking frame: "
                   "registered from the track's prediction, no pocket search")
    elif q is not None and m.target is not None:
        t = m.target
        out.append(f"quality: fitness r {q.fitness:.3f}  rmse {q.rmse_mm:.2f} mm  Q {q.q:.3f}   slice z0 "
                   f"{t.pair.z0:.0f} mm   pockets {t.pair.left.width_mm:.0f} x {t.pair.left.height_mm:.0f}, "
                   f"{t.pair.right.width_mm:.0f} x {t.pair.right.height_mm:.0f} mm")
    truth = next((g for g in (frame.ground_truth or {}).get("pallets", []) if g.get("target")), None)
    if truth is not None:
        line = (f"truth: x {truth['x_mm']:.1f}  y {truth['y_mm']:.1f}  z {truth['z_mm']:.1f} mm  "
                f"yaw {truth['yaw_deg']:.2f} deg")
        if p is not None:
            e = math.dist((p.x_mm, p.y_mm, p.z_mm), (truth["x_mm"], truth["y_mm"], truth["z_mm"]))
            line += f"   error {e:.1f} mm, {abs(p.yaw_deg - truth['yaw_deg']):.2f} deg"
        out.append(line)
    timings = "  ".join(f"{k} {v:.1f}" for k, v in m.timings_ms.items())
    out.append(f"stages (ms): {timings}")
    out.append("grey: holes of all slices; green/yellow: pocket pair (accepted/not); orange: other candidates; "
               "cyan: template at refined pose; white box: ROI; whitened: chosen slice")
    return out
